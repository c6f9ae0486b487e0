# starnetd image (CPU only). The build context is the repository root:
#   docker build -f deploy/Dockerfile -t starnetd .
# Docker reads .dockerignore from the context root, not from here. Keep these out of the
# context (list them in a root .dockerignore if one is added): .git .venv runs out data
# .hypothesis .pytest_cache **/__pycache__ *.egg-info build. Only the paths COPY'd below are
# needed, and neither the training data nor the runs are needed at run time.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    RUST_LOG=warn

WORKDIR /app

# CPU torch first, from PyTorch's CPU index. It then satisfies pyproject's torch requirement, so
# `pip install .` doesn't pull the multi-GB CUDA build from PyPI. It is its own layer, kept in
# cache while the code changes.
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

COPY pyproject.toml README.md ./
COPY starnetd/ starnetd/
RUN pip install . && python -c "import torch; assert not torch.version.cuda, torch.version.cuda"

# Checkpoints (models/best.pt is the default). Copied after the install so that a new model
# doesn't reinstall the package.
COPY models/ models/
# Default configs. Compose mounts its own copies over them.
COPY deploy/starnetd.toml deploy/zenoh-client.json5 /etc/starnetd/

# The decoder's native kernels (starnetd/model/native) need g++ and ninja at run time to build
# for the host's CPU; this slim image has neither, so it runs the ATen path (status:
# decoder_kernels.running = "aten", with the reason). For the native path, add
# `RUN apt-get update && apt-get install -y --no-install-recommends g++ ninja-build` and
# `ENV STARNETD_NATIVE_DIR=/tmp/starnetd-native` (a writable folder; the first start builds).

# A non-root user, with fixed ids so that mounted secrets can be chowned to it on the host.
RUN groupadd --system --gid 10001 starnetd \
    && useradd --system --uid 10001 --gid starnetd --no-create-home \
       --home-dir /nonexistent --shell /usr/sbin/nologin starnetd
USER starnetd:starnetd

# 7447/tcp: only the router service listens (Zenoh's default port).
EXPOSE 7447

ENTRYPOINT ["starnetd"]
CMD ["run", "--model", "/app/models/best.pt", "--config", "/etc/starnetd/starnetd.toml", "--zenoh-config", "/etc/starnetd/zenoh-client.json5"]
