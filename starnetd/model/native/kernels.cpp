// The fused decoder's rollout in one call (its set-up and every step), and the streaming
// engine's hub and encoder tick in another (model/native/__init__.py builds this file for the
// CPU it runs on; model/fused.py calls it).
//
// Why: at a few agents a decoder step is ~30 small ATen ops of ~10 us each whatever their size,
// and a tick's hub and encoder ~100, so the small-crowd tick is dispatcher cost, not
// arithmetic (issue 16). Each function here does one stage of a step (a cell's nonlinearities
// and update, with a decoder step's base and stream term added as it reads the gates; the head
// and the world step, the crowd's max-pool, the per-agent feature) over raw rows: one call
// where the Python path makes four to ten. Small GEMMs are register tiles (`gemm`); large ones
// stay in ATen (MKL does them as well or better).
//
// float32, rows split over torch's intra-op threads (at::parallel_for), whose bodies capture
// by value: captured by reference, the pointers and sizes are reloaded through the closure in
// every iteration (a store may alias them) and the inner loops stay scalar (measured, the head
// of 2000 rows: 1066 us against 117). The loops are written to be vectorised by the compiler
// for whatever -march the build names (but two AVX2 parts, written with FMA intrinsics: the
// GEMM tile, `gemm`, and the float32 cell activation, `Exp8`); exp is a polynomial (Cephes'
// expf: relative error ~2e-7 over the clamped range) so that it vectorises too.

#include <torch/extension.h>

#include <ATen/Parallel.h>
#include <ATen/ThreadLocalState.h>
#include <dlfcn.h>
#include <omp.h>
#include <sched.h>
#include <sys/syscall.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <atomic>
#include <chrono>
#include <cmath>
#include <tuple>
#include <type_traits>
#include <cstdint>
#include <cstring>
#include <limits>
#include <string>
#include <vector>

namespace {

// elements (rows x width) per parallel task: below this many a call runs on one thread (a
// small crowd's step costs less than waking the pool)
constexpr int64_t kGrainElements = 1 << 15;

inline float exp_approx(float x) {
  // clamped so that 2^n stays a normal float; exp(-87.3) ~ 1e-38 is 0 for every use here
  x = x > 88.3f ? 88.3f : x;
  x = x < -87.3f ? -87.3f : x;
  // n = round(x log2 e) by the 1.5 * 2^23 trick (with floorf GCC 12 left the loop scalar here)
  const float n = (x * 1.44269504088896341f + 12582912.0f) - 12582912.0f;
  float r = x - n * 0.693359375f;
  r = r + n * 2.12194440e-4f;  // ln 2 in two parts: the reduction adds no rounding of note
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  const int32_t bits = (static_cast<int32_t>(n) + 127) << 23;
  float scale;
  std::memcpy(&scale, &bits, sizeof(scale));
  return p * scale;
}

inline float sigmoid(float x) { return 1.0f / (1.0f + exp_approx(-x)); }

inline float tanh_approx(float x) { return 1.0f - 2.0f / (exp_approx(2.0f * x) + 1.0f); }

// starnet.bump: x exp((1 - x^2) / 2), x clamped to +-limit first
inline float bump(float x, float limit) {
  x = x > limit ? limit : x;
  x = x < -limit ? -limit : x;
  return x * exp_approx(0.5f - 0.5f * x * x);
}

// float32 -> bfloat16 bits, rounded to nearest even (finite x: h and its like are bounded)
inline uint16_t to_bfloat16(float x) {
  uint32_t bits;
  std::memcpy(&bits, &x, sizeof(bits));
  bits += 0x7FFFu + ((bits >> 16) & 1u);
  return static_cast<uint16_t>(bits >> 16);
}

// MKL's bfloat16 GEMM with a float32 product, c = alpha a b + beta c (cblas_gemm_bf16bf16f32;
// row-major, LP64 ints), found in the libtorch_cpu that torch links MKL into. Why: ATen's
// bfloat16 mm rounds its product to bfloat16, and adding that to float32 is a mixed-dtype op
// of its own (measured, 2000 x 64 x 256 on AMX, 2 threads: mm 58 us, the widening add 105;
// this call 66 us for both, against 313 in float32). Null where the symbol is not there (a
// torch without MKL) or gives a wrong product: the decoder then uses ATen's ops.
using Bf16GemmF32 = void (*)(int layout, int trans_a, int trans_b, int m, int n, int k,
                             float alpha, const uint16_t* a, int lda, const uint16_t* b, int ldb,
                             float beta, float* c, int ldc);
constexpr int kCblasRowMajor = 101, kCblasNoTrans = 111;

Bf16GemmF32 find_bf16_gemm() {
  void* torch_cpu = dlopen("libtorch_cpu.so", RTLD_LAZY | RTLD_NOLOAD);
  if (torch_cpu == nullptr) return nullptr;
  auto fn = reinterpret_cast<Bf16GemmF32>(dlsym(torch_cpu, "cblas_gemm_bf16bf16f32"));
  dlclose(torch_cpu);  // NOLOAD took a reference; torch keeps its own
  if (fn == nullptr) return nullptr;
  // [1 2; 3 4] [5; 6] + [1; 1] = [18; 40], exact in bfloat16: the interface is the one assumed
  const uint16_t a[4] = {to_bfloat16(1), to_bfloat16(2), to_bfloat16(3), to_bfloat16(4)};
  const uint16_t b[2] = {to_bfloat16(5), to_bfloat16(6)};
  float c[2] = {1.0f, 1.0f};
  fn(kCblasRowMajor, kCblasNoTrans, kCblasNoTrans, 2, 1, 2, 1.0f, a, 2, b, 1, 1.0f, c, 1);
  return c[0] == 18.0f && c[1] == 40.0f ? fn : nullptr;
}

Bf16GemmF32 mkl_bf16_gemm() {
  static const Bf16GemmF32 fn = find_bf16_gemm();
  return fn;
}

// whether rollouts use MKL's bfloat16 GEMM where there is one (use_bfloat16_gemm: the tests
// run ATen's on a machine that has both)
std::atomic<bool> prefer_mkl_bf16{true};

Bf16GemmF32 bf16_gemm() { return prefer_mkl_bf16.load() ? mkl_bf16_gemm() : nullptr; }

std::string bfloat16_gemm_name() { return bf16_gemm() ? "mkl" : "aten"; }

// c [M, N] (row stride ldc) = a [M, K] b [K, N] in float32, a and b contiguous bfloat16 bits:
// the one way the kernels call `fn` (beta 0: c is written, not read)
void bf16_mm_into(Bf16GemmF32 fn, int64_t m, int64_t n, int64_t k, const uint16_t* a,
                  const uint16_t* b, float* c, int64_t ldc) {
  fn(kCblasRowMajor, kCblasNoTrans, kCblasNoTrans, static_cast<int>(m), static_cast<int>(n),
     static_cast<int>(k), 1.0f, a, static_cast<int>(k), b, static_cast<int>(n), 0.0f, c,
     static_cast<int>(ldc));
}

void use_bfloat16_gemm(const std::string& name) {
  TORCH_CHECK(name == "mkl" || name == "aten", "use_bfloat16_gemm: 'mkl' or 'aten', got ", name);
  TORCH_CHECK(name == "aten" || mkl_bf16_gemm(),
              "use_bfloat16_gemm: no MKL bfloat16 GEMM in this torch (cblas_gemm_bf16bf16f32)");
  prefer_mkl_bf16.store(name == "mkl");
}

void check_f32(const torch::Tensor& t, const char* name, int64_t dims) {
  TORCH_CHECK(t.scalar_type() == torch::kFloat32 && t.device().is_cpu(), name,
              ": expected a float32 CPU tensor, got ", t.scalar_type(), " on ", t.device());
  TORCH_CHECK(t.dim() == dims, name, ": expected ", dims, " dimensions, got ", t.sizes());
  TORCH_CHECK(t.stride(dims - 1) == 1, name, ": its last dimension must be contiguous");
}

// an index tensor: contiguous int64, every entry in [0, size) (checked once, so that the
// loops read memory they own)
void check_index(const torch::Tensor& t, const char* name, int64_t size) {
  TORCH_CHECK(t.scalar_type() == torch::kInt64 && t.device().is_cpu() && t.dim() == 1 &&
                  t.is_contiguous(),
              name, ": expected a contiguous int64 CPU vector, got ", t.scalar_type(), " ",
              t.sizes());
  const int64_t* p = t.data_ptr<int64_t>();
  for (int64_t k = 0; k < t.numel(); ++k) {  // a raw loop: an ATen min / max is two more ops
    TORCH_CHECK(p[k] >= 0 && p[k] < size, name, "[", k, "] = ", p[k], ", expected [0, ", size,
                ")");
  }
}

// positions p [R, 2] and a 2 -> W embedding's weights [2, W], both contiguous float32: what the
// pool and the feature read p W with
void check_points_and_embedding(const torch::Tensor& p, const torch::Tensor& embed_t,
                                const char* name) {
  check_f32(p, "p", 2);
  check_f32(embed_t, name, 2);
  TORCH_CHECK(p.is_contiguous() && p.size(1) == 2, "p: expected a contiguous [R, 2]");
  TORCH_CHECK(embed_t.is_contiguous() && embed_t.size(0) == 2, name, ": expected [2, W], got ",
              embed_t.sizes());
}

int64_t grain_rows(int64_t width) { return std::max<int64_t>(1, kGrainElements / std::max<int64_t>(width, 1)); }

// out = base + a b, float32: a [M, K] (any row stride), b [K, N] contiguous, base [N] (a bias,
// every row) or [M, N] (any row stride; may be out itself). Why not at::addmm_out: at small
// shapes (M up to a few hundred rows, K and N 32..512) MKL's call costs more than the arithmetic
// (measured on one AVX-512 core: 20 x 98 x 256 in 22.5 us against 15.5 here, 8 x 96 x 128 in
// 12.3 against 4.3, 200 x 98 x 256 in 174 against 134). A register tile of TileRows rows x
// TileCols columns accumulates over K; the compiler vectorises its columns for the build's
// -march. Its accumulators must fit the vector registers, or every FMA reloads a spilled one:
// AVX-512's 32 zmm hold 4 x 64 (16 registers); AVX2's 16 ymm hold 6 x 16 (12, the two halves
// of B's row k and the broadcast), written with FMA intrinsics. Measured on one core of an AMD EPYC
// (AVX2), 200 x 64 x 256: the AVX-512 shape 169 us, the compiler's best AVX2 shape (3 x 32)
// 122, 6 x 16 82, MKL 83; on two, 103, 76, 39 and 48.
#if defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>
#define STARNETD_FMA16 1
// Rows x 16 columns in two ymm accumulators a row, written out: GCC leaves a 16-wide loop of
// the generic tile below scalar. Always inlined: compiled on its own (as it was once the tail
// tiles below instantiated more of it), GCC kept `acc` in memory and stored every accumulator
// after each FMA (100 x 98 x 256: 159 us against 62).
template <int Rows>
[[gnu::always_inline]] inline void gemm_tile_fma16(const float* a, int64_t lda, const float* b,
                                                   int64_t ldb, const float* base,
                                                   int64_t ldbase, float* out, int64_t ldo,
                                                   int64_t k_len) {
  __m256 acc[Rows][2];
  for (int i = 0; i < Rows; ++i) {
    acc[i][0] = _mm256_loadu_ps(base + i * ldbase);
    acc[i][1] = _mm256_loadu_ps(base + i * ldbase + 8);
  }
  for (int64_t k = 0; k < k_len; ++k) {
    const __m256 b0 = _mm256_loadu_ps(b + k * ldb), b1 = _mm256_loadu_ps(b + k * ldb + 8);
    for (int i = 0; i < Rows; ++i) {
      const __m256 ak = _mm256_broadcast_ss(a + i * lda + k);
      acc[i][0] = _mm256_fmadd_ps(ak, b0, acc[i][0]);
      acc[i][1] = _mm256_fmadd_ps(ak, b1, acc[i][1]);
    }
  }
  for (int i = 0; i < Rows; ++i) {
    _mm256_storeu_ps(out + i * ldo, acc[i][0]);
    _mm256_storeu_ps(out + i * ldo + 8, acc[i][1]);
  }
}
#endif

template <int Rows, int Cols>
[[gnu::always_inline]] inline void gemm_tile(const float* a, int64_t lda, const float* b,
                                             int64_t ldb, const float* base, int64_t ldbase,
                                             float* out, int64_t ldo, int64_t k_len) {
#ifdef STARNETD_FMA16
  if constexpr (Cols == 16) {
    gemm_tile_fma16<Rows>(a, lda, b, ldb, base, ldbase, out, ldo, k_len);
  } else
#endif
  {
    float acc[Rows][Cols];
    for (int i = 0; i < Rows; ++i)
      for (int j = 0; j < Cols; ++j) acc[i][j] = base[i * ldbase + j];
    for (int64_t k = 0; k < k_len; ++k) {
      const float* __restrict bk = b + k * ldb;
      for (int i = 0; i < Rows; ++i) {
        const float ak = a[i * lda + k];
        for (int j = 0; j < Cols; ++j) acc[i][j] += ak * bk[j];
      }
    }
    for (int i = 0; i < Rows; ++i)
      for (int j = 0; j < Cols; ++j) out[i * ldo + j] = acc[i][j];
  }
}

// `Rows` rows across every column (a multiple of 32): full tiles, then a 32-wide one. (The
// generic tile 16 wide is no step between: GCC 12 leaves it scalar, measured 25 us for 20 x 32
// x 32 against 3.2 with 32-wide tiles; and with FMA a 16-wide tile is gemm_tile_fma16.)
template <int Rows, int Cols>
void gemm_rows(const float* a, int64_t lda, const float* b, int64_t n, const float* base,
               int64_t ldbase, float* out, int64_t ldo, int64_t k_len) {
  int64_t j = 0;
  for (; j + Cols <= n; j += Cols)
    gemm_tile<Rows, Cols>(a, lda, b + j, n, base + j, ldbase, out + j, ldo, k_len);
  for (; j < n; j += 32)
    gemm_tile<Rows, 32>(a, lda, b + j, n, base + j, ldbase, out + j, ldo, k_len);
}

// A GEMM's last rows, fewer than a tile's (`rows` of at most MaxRows), as one tile of that many
// rows. Why: one-row tiles (before) hold two accumulators a column tile, so each FMA waits on
// the one before (4 cycles); ten people's 100 rows a thread on AVX2 end in 4 such rows, whose
// step GEMM then took about a sixth of the whole.
template <int MaxRows, int Cols>
void gemm_rows_tail(int64_t rows, const float* a, int64_t lda, const float* b, int64_t n,
                    const float* base, int64_t ldbase, float* out, int64_t ldo, int64_t k_len) {
  if constexpr (MaxRows >= 1) {
    if (rows == MaxRows) {
      gemm_rows<MaxRows, Cols>(a, lda, b, n, base, ldbase, out, ldo, k_len);
    } else {
      gemm_rows_tail<MaxRows - 1, Cols>(rows, a, lda, b, n, base, ldbase, out, ldo, k_len);
    }
  }
}

// The tile shapes the kernels are built with: this build's (by its -march) runs; the test
// entry (gemm_with_tile) runs either, so each is checked on every CPU.
struct TileShape {
  int rows, cols;
};
#ifdef STARNETD_FMA16
constexpr TileShape kTileAvx512{4, 64}, kTileAvx2{6, 16};
#else  // no FMA (no CPU here): the generic tile's best AVX2 shape
constexpr TileShape kTileAvx512{4, 64}, kTileAvx2{3, 32};
#endif
#if defined(__AVX512F__)
constexpr TileShape kTile = kTileAvx512;
#else
constexpr TileShape kTile = kTileAvx2;
#endif
constexpr int64_t kTiledMultiplyAdds = int64_t{1} << 23;  // larger products go to MKL

template <int Rows, int Cols>
void gemm_tiled(const torch::Tensor& out, const torch::Tensor& base, const torch::Tensor& a,
                const torch::Tensor& b) {
  const int64_t m = a.size(0), k_len = a.size(1), n = b.size(1);
  const float* ap = a.data_ptr<float>();
  const float* bp = b.data_ptr<float>();
  const float* cp = base.data_ptr<float>();
  float* op = out.data_ptr<float>();
  const int64_t lda = a.stride(0), ldc = base.dim() == 1 ? 0 : base.stride(0), ldo = out.stride(0);
  const int64_t tiles = (m + Rows - 1) / Rows;
  // a task of at least ~2^20 multiply-adds (~15 us): below that, waking the pool costs more
  // (at 2^18 a one-person tick spent a third of its decode in libgomp's barrier)
  const int64_t tile_work = std::max<int64_t>(1, Rows * k_len * n);
  const int64_t grain = std::max<int64_t>(1, (int64_t{1} << 20) / tile_work);
  at::parallel_for(0, tiles, grain, [=](int64_t begin, int64_t end) {
    for (int64_t t = begin; t < end; ++t) {
      const int64_t r = t * Rows;
      const float* ar = ap + r * lda;
      const float* cr = cp + r * ldc;
      float* orow = op + r * ldo;
      if (r + Rows <= m) {
        gemm_rows<Rows, Cols>(ar, lda, bp, n, cr, ldc, orow, ldo, k_len);
      } else {
        gemm_rows_tail<Rows - 1, Cols>(m - r, ar, lda, bp, n, cr, ldc, orow, ldo, k_len);
      }
    }
  });
}

void check_gemm(const torch::Tensor& out, const torch::Tensor& base, const torch::Tensor& a,
                const torch::Tensor& b) {
  check_f32(out, "out", 2);
  check_f32(a, "a", 2);
  check_f32(b, "b", 2);
  TORCH_CHECK(base.scalar_type() == torch::kFloat32 && base.device().is_cpu() &&
                  base.stride(-1) == 1 && (base.dim() == 1 || base.dim() == 2),
              "base: expected a float32 CPU bias [N] or [M, N] with contiguous rows");
  const int64_t m = a.size(0), k_len = a.size(1), n = b.size(1);
  TORCH_CHECK(b.is_contiguous() && b.size(0) == k_len && out.size(0) == m && out.size(1) == n &&
                  (base.dim() == 1 ? base.size(0) == n : base.size(0) == m && base.size(1) == n),
              "gemm: a ", a.sizes(), ", b ", b.sizes(), ", base ", base.sizes(), ", out ",
              out.sizes());
}

// MKL where the tiles have nothing to win: a width they do not cover (no model here has one),
// or a product large enough that its call costs little beside it (measured, 2 threads: 20 x 98
// x 256 21 us here against 32, 400 x 96 x 128 86 against 115, 800 x 66 x 256 even, 2000 x 98 x
// 256 1369 against 1198)
bool gemm_by_mkl(const torch::Tensor& a, const torch::Tensor& b) {
  const int64_t m = a.size(0), k_len = a.size(1), n = b.size(1);
  return n % 32 != 0 || m * k_len * n > kTiledMultiplyAdds;
}

void gemm(torch::Tensor out, const torch::Tensor& base, const torch::Tensor& a,
          const torch::Tensor& b) {
  check_gemm(out, base, a, b);
  if (gemm_by_mkl(a, b)) {
    at::addmm_out(out, base, a, b);
    return;
  }
  gemm_tiled<kTile.rows, kTile.cols>(out, base, a, b);
}

// out = a b (gemm without a base; zeros: [N] zeros, the tiles' base): where gemm calls MKL,
// its mm (at::addmm_out first copies the base into out, a pass over out of its own: 4 % of a
// 100-track rollout's samples). The decoder's step adds its base as it activates.
void gemm_product(torch::Tensor out, const torch::Tensor& zeros, const torch::Tensor& a,
                  const torch::Tensor& b) {
  check_gemm(out, zeros, a, b);
  if (gemm_by_mkl(a, b)) {
    at::mm_out(out, a, b);
    return;
  }
  gemm_tiled<kTile.rows, kTile.cols>(out, zeros, a, b);
}

// gemm with a given tile shape, "avx512" or "avx2" (the generic 3 x 32 where the build has no
// FMA), whatever this build's: for the tests.
void gemm_with_tile(torch::Tensor out, const torch::Tensor& base, const torch::Tensor& a,
                    const torch::Tensor& b, const std::string& tile) {
  check_gemm(out, base, a, b);
  TORCH_CHECK(b.size(1) % 32 == 0, "gemm_with_tile: N must be a multiple of 32, got ", b.size(1));
  if (tile == "avx512") {
    gemm_tiled<kTileAvx512.rows, kTileAvx512.cols>(out, base, a, b);
  } else if (tile == "avx2") {
    gemm_tiled<kTileAvx2.rows, kTileAvx2.cols>(out, base, a, b);
  } else {
    TORCH_CHECK(false, "gemm_with_tile: tile must be \"avx512\" or \"avx2\", got \"", tile, "\"");
  }
}

// this build's tile shape: "avx512", "avx2" (6 x 16 with FMA intrinsics), or "generic" (a CPU
// without AVX2 and FMA, none here: the generic 3 x 32)
std::string gemm_tile_name() {
  if (kTile.cols == kTileAvx512.cols) return "avx512";
#ifdef STARNETD_FMA16
  return "avx2";
#else
  return "generic";
#endif
}

// out = a b in float32 from bfloat16 a [M, K] and b [K, N], both contiguous, by the GEMM a
// bfloat16 rollout step runs (MKL's; the benchmark times it)
void bfloat16_mm(torch::Tensor out, const torch::Tensor& a, const torch::Tensor& b) {
  check_f32(out, "out", 2);
  TORCH_CHECK(a.scalar_type() == at::kBFloat16 && b.scalar_type() == at::kBFloat16 &&
                  a.is_contiguous() && b.is_contiguous() && out.is_contiguous() &&
                  a.dim() == 2 && b.dim() == 2 && a.size(1) == b.size(0) &&
                  out.size(0) == a.size(0) && out.size(1) == b.size(1),
              "bfloat16_mm: a ", a.sizes(), ", b ", b.sizes(), ", out ", out.sizes());
  const Bf16GemmF32 fn = bf16_gemm();
  TORCH_CHECK(fn, "bfloat16_mm: this torch has no MKL bfloat16 GEMM (or it is switched off)");
  bf16_mm_into(fn, a.size(0), b.size(1), a.size(1),
               reinterpret_cast<const uint16_t*>(a.data_ptr()),
               reinterpret_cast<const uint16_t*>(b.data_ptr()), out.data_ptr<float>(),
               out.size(1));
}

// The default (non per-agent) interaction's stream term of a decoder step's pre-activations,
// u_x G_x + u_y G_y with (G_x | G_y) the gates of the row's stream, added by activate_rows as
// it reads them rather than in a pass of its own over the gates (a read and a write of them a
// step, megabytes at 100 tracks): u [R, 2] with row stride us, gates [S * H, 2 W] contiguous
// (W = 4 Hd), row_stream [R].
struct StreamTerm {
  const float* u = nullptr;
  int64_t us = 0;
  const float* gates = nullptr;
  const int64_t* row_stream = nullptr;
  int64_t width = 0;
};

// One row's share of a StreamTerm: u_x, u_y and its stream's G_x, G_y
struct RowStream {
  float ux = 0, uy = 0;
  const float* gx = nullptr;
  const float* gy = nullptr;
};

inline RowStream row_stream_of(const StreamTerm& st, int64_t r) {
  const float* gx = st.gates + st.row_stream[r] * 2 * st.width;
  return {st.u[r * st.us], st.u[r * st.us + 1], gx, gx + st.width};
}

// exp_approx, sigmoid and tanh_approx on 8 lanes, with AVX2 and FMA intrinsics: the same
// polynomial, clamps and divisions, within an ulp (the FMA contractions are not all the
// compiler's: p r r + r + 1 is fma(p r, r, r + 1) here); a NaN stays NaN, as in the scalar
// clamps (min and max return their second operand for a NaN: x goes second). Why: GCC's
// vectorisation of the scalar functions reloads their dozen constants from the stack in every
// loop of every row and clamps by compares and blends; here they stay in registers and the
// clamps are min / max (measured on an AMD EPYC, AVX2, one core, 100 rows of 64 units: 19.0
// us against 23.6). AVX-512 builds keep the compiler's 16-lane loops.
#ifdef STARNETD_FMA16
struct Exp8 {
  const __m256 hi = _mm256_set1_ps(88.3f), lo = _mm256_set1_ps(-87.3f);
  const __m256 log2e = _mm256_set1_ps(1.44269504088896341f), shifter = _mm256_set1_ps(12582912.0f);
  const __m256 ln2_hi = _mm256_set1_ps(0.693359375f), ln2_lo = _mm256_set1_ps(2.12194440e-4f);
  const __m256 p0 = _mm256_set1_ps(1.9875691500e-4f), p1 = _mm256_set1_ps(1.3981999507e-3f);
  const __m256 p2 = _mm256_set1_ps(8.3334519073e-3f), p3 = _mm256_set1_ps(4.1665795894e-2f);
  const __m256 p4 = _mm256_set1_ps(1.6666665459e-1f), p5 = _mm256_set1_ps(5.0000001201e-1f);
  const __m256 one = _mm256_set1_ps(1.0f), two = _mm256_set1_ps(2.0f);
  const __m256i bias = _mm256_set1_epi32(127);

  [[gnu::always_inline]] __m256 exp(__m256 x) const {
    x = _mm256_max_ps(lo, _mm256_min_ps(hi, x));
    const __m256 n = _mm256_sub_ps(_mm256_fmadd_ps(x, log2e, shifter), shifter);
    __m256 r = _mm256_fnmadd_ps(n, ln2_hi, x);
    r = _mm256_fmadd_ps(n, ln2_lo, r);
    __m256 p = _mm256_fmadd_ps(p0, r, p1);
    p = _mm256_fmadd_ps(p, r, p2);
    p = _mm256_fmadd_ps(p, r, p3);
    p = _mm256_fmadd_ps(p, r, p4);
    p = _mm256_fmadd_ps(p, r, p5);
    p = _mm256_fmadd_ps(_mm256_mul_ps(p, r), r, _mm256_add_ps(r, one));
    const __m256i bits = _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvttps_epi32(n), bias), 23);
    return _mm256_mul_ps(p, _mm256_castsi256_ps(bits));
  }
  [[gnu::always_inline]] __m256 sigmoid(__m256 x) const {
    return _mm256_div_ps(one, _mm256_add_ps(one, exp(_mm256_sub_ps(_mm256_setzero_ps(), x))));
  }
  [[gnu::always_inline]] __m256 tanh(__m256 x) const {
    return _mm256_sub_ps(one, _mm256_div_ps(two, _mm256_add_ps(exp(_mm256_mul_ps(two, x)), one)));
  }
};

// One row of activate_rows (float32 h, no h_low) on 8 lanes; the units past a multiple of 8
// by the scalar functions. act: the row's scratch [4 hd].
template <bool WithBase, bool WithStream>
[[gnu::always_inline]] inline void activate_row8(const Exp8& k, const float* g, const float* b,
                                                 const RowStream& st, float* cr, float* hr,
                                                 float* act, int64_t hd) {
  const float ux = st.ux, uy = st.uy;
  const float *gx = st.gx, *gy = st.gy;
  const __m256 vx = _mm256_set1_ps(ux), vy = _mm256_set1_ps(uy);
  const auto pre = [&](int64_t j) {
    __m256 x = _mm256_loadu_ps(g + j);
    if constexpr (WithBase) x = _mm256_add_ps(x, _mm256_loadu_ps(b + j));
    if constexpr (WithStream)
      x = _mm256_add_ps(x, _mm256_fmadd_ps(vx, _mm256_loadu_ps(gx + j),
                                           _mm256_mul_ps(vy, _mm256_loadu_ps(gy + j))));
    return x;
  };
  const auto pre1 = [&](int64_t j) {
    float x = WithBase ? g[j] + b[j] : g[j];
    if constexpr (WithStream) x += ux * gx[j] + uy * gy[j];
    return x;
  };
  int64_t j = 0;
  for (; j + 8 <= 3 * hd; j += 8) _mm256_storeu_ps(act + j, k.sigmoid(pre(j)));
  for (; j < 3 * hd; ++j) act[j] = sigmoid(pre1(j));
  for (j = 3 * hd; j + 8 <= 4 * hd; j += 8) _mm256_storeu_ps(act + j, k.tanh(pre(j)));
  for (; j < 4 * hd; ++j) act[j] = tanh_approx(pre1(j));
  for (j = 0; j + 8 <= hd; j += 8) {
    const __m256 c = _mm256_fmadd_ps(_mm256_loadu_ps(act + hd + j), _mm256_loadu_ps(cr + j),
                                     _mm256_mul_ps(_mm256_loadu_ps(act + j),
                                                   _mm256_loadu_ps(act + 3 * hd + j)));
    _mm256_storeu_ps(cr + j, c);
    _mm256_storeu_ps(hr + j, _mm256_mul_ps(_mm256_loadu_ps(act + 2 * hd + j), k.tanh(c)));
  }
  for (; j < hd; ++j) {
    cr[j] = act[hd + j] * cr[j] + act[j] * act[3 * hd + j];
    hr[j] = act[2 * hd + j] * tanh_approx(cr[j]);
  }
}
#endif

// Which loops activate_rows runs a float32 row with: the 8-lane intrinsics ("avx2") or the
// compiler's vectorisation of the scalar functions ("generic"). This build's by its -march;
// use_activation switches it for the process (the tests run each on every CPU with AVX2).
enum class ActivatePath { kGeneric, kAvx2 };
#if defined(STARNETD_FMA16) && !defined(__AVX512F__)
constexpr ActivatePath kActivatePath = ActivatePath::kAvx2;
#else
constexpr ActivatePath kActivatePath = ActivatePath::kGeneric;
#endif
std::atomic<ActivatePath> activate_path{kActivatePath};

void use_activation(const std::string& name) {
  TORCH_CHECK(name == "avx2" || name == "generic",
              "use_activation: 'avx2' or 'generic', got ", name);
#ifndef STARNETD_FMA16
  TORCH_CHECK(name == "generic", "use_activation: this build has no AVX2 and FMA loops");
#endif
  activate_path.store(name == "avx2" ? ActivatePath::kAvx2 : ActivatePath::kGeneric);
}

std::string activation_name() {
  return activate_path.load() == ActivatePath::kAvx2 ? "avx2" : "generic";
}

// An LSTM cell's step after its GEMM over raw rows: gates [R, 4H] (i, f, o, g: the fused
// layout's order; with WithBase, their pre-activations are gates + base), c [R, H] updated in
// place, h [R, H] = o tanh(c), c = f c + i g; with WithLow, h also into h_low in bfloat16 (the
// next step's GEMM operand, rounded to nearest even as ATen's cast does). The gates are read,
// not written.
//
// A row in three passes (the gates' nonlinearities into a scratch row, the cell, h) rather
// than one loop doing all of a unit: a unit's five exp polynomials and divisions are one chain
// of dependent operations (gate -> cell -> tanh(cell)) some 150 cycles long, and the one loop
// left the core waiting on it (measured on an AMD EPYC, AVX2, one core, 100 rows: 28.5 us, 4.5
// ns a unit). In a pass every vector is independent of the next, so the core overlaps them.
template <bool WithBase, bool WithLow, bool WithStream = false>
void activate_rows(const float* gp, int64_t gs, const float* bp, int64_t bs, float* cp,
                   int64_t cs, float* hp, int64_t hs, uint16_t* lp, int64_t ls, int64_t rows,
                   int64_t hd, StreamTerm stream = {}) {
  [[maybe_unused]] const ActivatePath path = activate_path.load();
  at::parallel_for(0, rows, grain_rows(4 * hd), [=](int64_t begin, int64_t end) {
    std::vector<float> scratch(4 * hd);  // a row's sigma(i), sigma(f), sigma(o), tanh(g)
    float* __restrict act = scratch.data();
    // row r's stream term (none without WithStream)
    const auto stream_of = [&](int64_t r) {
      if constexpr (WithStream) return row_stream_of(stream, r);
      return RowStream{};
    };
#ifdef STARNETD_FMA16
    if constexpr (!WithLow) {
      if (path == ActivatePath::kAvx2) {
        const Exp8 k;
        for (int64_t r = begin; r < end; ++r)
          activate_row8<WithBase, WithStream>(k, gp + r * gs, WithBase ? bp + r * bs : nullptr,
                                              stream_of(r), cp + r * cs, hp + r * hs, act, hd);
        return;
      }
    }
#endif
    for (int64_t r = begin; r < end; ++r) {
      const float* __restrict g = gp + r * gs;
      const float* __restrict b = WithBase ? bp + r * bs : g;
      float* __restrict cr = cp + r * cs;
      float* __restrict hr = hp + r * hs;
      uint16_t* __restrict lr = WithLow ? lp + r * ls : nullptr;
      const RowStream st = stream_of(r);
      const float ux = st.ux, uy = st.uy;
      const float* __restrict gx = st.gx;  // read only WithStream
      const float* __restrict gy = st.gy;
      // omp simd: without it GCC 12 leaves these loops scalar once base or h_low is in them
      // ("no vectype"; measured, the bfloat16 tick at N = 100 2.7 x the float32 one)
#pragma omp simd
      for (int64_t j = 0; j < 3 * hd; ++j) {
        float x = WithBase ? g[j] + b[j] : g[j];
        if constexpr (WithStream) x += ux * gx[j] + uy * gy[j];
        act[j] = sigmoid(x);
      }
#pragma omp simd
      for (int64_t j = 3 * hd; j < 4 * hd; ++j) {
        float x = WithBase ? g[j] + b[j] : g[j];
        if constexpr (WithStream) x += ux * gx[j] + uy * gy[j];
        act[j] = tanh_approx(x);
      }
#pragma omp simd
      for (int64_t j = 0; j < hd; ++j) cr[j] = act[hd + j] * cr[j] + act[j] * act[3 * hd + j];
#pragma omp simd
      for (int64_t j = 0; j < hd; ++j) {
        const float out = act[2 * hd + j] * tanh_approx(cr[j]);
        hr[j] = out;
        if (WithLow) lr[j] = to_bfloat16(out);
      }
    }
  });
}

// An LSTM cell's step after its GEMM: gates [R, 4H] (i, f, o, g), c [R, H] updated in place,
// h [R, H] (any row stride: the step GEMM operand's columns) = o tanh(c), c = f c + i g.
void lstm_activate(const torch::Tensor& gates, torch::Tensor c, torch::Tensor h) {
  check_f32(gates, "gates", 2);
  check_f32(c, "c", 2);
  check_f32(h, "h", 2);
  const int64_t rows = gates.size(0), hd = c.size(1);
  TORCH_CHECK(gates.size(1) == 4 * hd && c.size(0) == rows && h.size(0) == rows && h.size(1) == hd,
              "lstm_activate: gates ", gates.sizes(), ", c ", c.sizes(), ", h ", h.sizes());
  activate_rows<false, false>(gates.data_ptr<float>(), gates.stride(0), nullptr, 0,
                              c.data_ptr<float>(), c.stride(0), h.data_ptr<float>(), h.stride(0),
                              nullptr, 0, rows, hd);
}

// The head and the world step: s = h W8^T + b8 [R, 2] (head_w = W8 [2, Hd]); the step in the world is s itself or,
// with a heading frame f = (f_x, f_y) per row, v R(a) s = (f_x s_x - f_y s_y, f_y s_x + f_x s_y);
// p_out = p_in + step; u (if defined) = p_out - origin; the step itself into world_step (if
// defined: the local feature's displacements). h [R, Hd] any row stride; frame, p_in, p_out,
// origin, world_step [R, 2]; u [R, 2] any row stride.
void head_step(const torch::Tensor& h, const torch::Tensor& head_w, const torch::Tensor& head_b,
               const c10::optional<torch::Tensor>& frame, const torch::Tensor& p_in,
               torch::Tensor p_out, const c10::optional<torch::Tensor>& u,
               const torch::Tensor& origin,
               const c10::optional<torch::Tensor>& world_step = c10::nullopt) {
  check_f32(h, "h", 2);
  TORCH_CHECK(head_w.is_contiguous() && head_w.size(0) == 2 && head_w.size(1) == h.size(1),
              "head_w: expected a contiguous [2, ", h.size(1), "], got ", head_w.sizes());
  const int64_t rows = h.size(0), hd = h.size(1);
  for (const torch::Tensor* t :
       std::initializer_list<const torch::Tensor*>{&p_in, &p_out, &origin}) {
    check_f32(*t, "p / origin", 2);
    TORCH_CHECK(t->size(0) == rows && t->size(1) == 2 && t->is_contiguous(),
                "head_step: expected contiguous [", rows, ", 2] positions, got ", t->sizes());
  }
  if (frame) {
    check_f32(*frame, "frame", 2);
    TORCH_CHECK(frame->is_contiguous() && frame->size(0) == rows && frame->size(1) == 2,
                "frame: expected a contiguous [", rows, ", 2]");
  }
  if (u) {
    check_f32(*u, "u", 2);
    TORCH_CHECK(u->size(0) == rows && u->size(1) == 2, "u: expected [", rows, ", 2]");
  }
  if (world_step) {
    check_f32(*world_step, "world_step", 2);
    TORCH_CHECK(world_step->is_contiguous() && world_step->size(0) == rows &&
                    world_step->size(1) == 2,
                "world_step: expected a contiguous [", rows, ", 2]");
  }
  float* wsp = world_step ? world_step->data_ptr<float>() : nullptr;
  const float* hp = h.data_ptr<float>();
  const float* w0 = head_w.data_ptr<float>();
  const float* w1 = w0 + hd;
  TORCH_CHECK(head_b.is_contiguous() && head_b.numel() == 2 &&
                  head_b.scalar_type() == torch::kFloat32, "head_b: expected float32 [2]");
  const float b0 = head_b.data_ptr<float>()[0], b1 = head_b.data_ptr<float>()[1];
  const float* fp = frame ? frame->data_ptr<float>() : nullptr;
  const float* pin = p_in.data_ptr<float>();
  float* pout = p_out.data_ptr<float>();
  float* up = u ? u->data_ptr<float>() : nullptr;
  const int64_t us = u ? u->stride(0) : 0;
  const float* op = origin.data_ptr<float>();
  const int64_t hs = h.stride(0);
  at::parallel_for(0, rows, grain_rows(2 * hd), [=](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const float* __restrict hr = hp + r * hs;
      float s0 = b0, s1 = b1;
#pragma omp simd reduction(+ : s0, s1)  // a vector sum without -ffast-math
      for (int64_t k = 0; k < hd; ++k) {
        s0 += hr[k] * w0[k];
        s1 += hr[k] * w1[k];
      }
      float step_x = s0, step_y = s1;
      if (fp != nullptr) {
        const float fx = fp[2 * r], fy = fp[2 * r + 1];
        step_x = fx * s0 - fy * s1;
        step_y = fy * s0 + fx * s1;
      }
      const float x = pin[2 * r] + step_x, y = pin[2 * r + 1] + step_y;
      if (wsp != nullptr) {
        wsp[2 * r] = step_x;
        wsp[2 * r + 1] = step_y;
      }
      pout[2 * r] = x;
      pout[2 * r + 1] = y;
      if (up != nullptr) {
        up[r * us] = x - op[2 * r];
        up[r * us + 1] = y - op[2 * r + 1];
      }
    }
  });
}

// The crowd max-pool for the hub: for each sample s and crowd g, m = max over g's agents a of
// p_a W [W = E (+ F)], p [S * A, 2] sample-major, embed_t [2, W], agent_group [A] (-> 0..G-1);
// m goes to both_max [S, G, W]; each hub stream h reads x = m[stream_group[h], :E] -
// crowd_origin[h] ([H, E]), as bump(x) where `use_bump`: pooled [S, H, E] (any stride over S
// and H: the hub operand's columns). Every crowd has a member (a rollout decodes them all).
void crowd_pool(const torch::Tensor& p, const torch::Tensor& embed_t,
                const torch::Tensor& agent_group, const torch::Tensor& stream_group,
                const torch::Tensor& crowd_origin, torch::Tensor pooled, torch::Tensor both_max,
                bool use_bump, double bump_limit) {
  check_points_and_embedding(p, embed_t, "embed_t");
  check_f32(crowd_origin, "crowd_origin", 2);
  check_f32(pooled, "pooled", 3);
  check_f32(both_max, "both_max", 3);
  check_index(agent_group, "agent_group", both_max.size(1));
  check_index(stream_group, "stream_group", both_max.size(1));
  const int64_t samples = pooled.size(0), streams = pooled.size(1), e = pooled.size(2);
  const int64_t width = embed_t.size(1), rows = p.size(0), groups = both_max.size(1);
  const int64_t agents = agent_group.size(0);
  TORCH_CHECK(rows == samples * agents && stream_group.size(0) == streams,
              "crowd_pool: ", rows, " rows for ", samples, " samples of ", agents,
              " agents; ", stream_group.size(0), " stream groups for ", streams, " streams");
  TORCH_CHECK(both_max.size(0) == samples && both_max.size(2) == width && width >= e &&
                  both_max.is_contiguous(),
              "both_max: expected a contiguous [", samples, ", G, ", width, "]");
  TORCH_CHECK(crowd_origin.size(0) == streams && crowd_origin.size(1) == e &&
                  crowd_origin.is_contiguous(),
              "crowd_origin: expected [", streams, ", ", e, "]");
  const float* pp = p.data_ptr<float>();
  const float* w = embed_t.data_ptr<float>();
  const int64_t* ag = agent_group.data_ptr<int64_t>();
  const int64_t* sg = stream_group.data_ptr<int64_t>();
  const float* co = crowd_origin.data_ptr<float>();
  float* out = pooled.data_ptr<float>();
  float* mp = both_max.data_ptr<float>();
  const int64_t ss = pooled.stride(0), hs = pooled.stride(1);
  const float limit = static_cast<float>(bump_limit);
  at::parallel_for(0, samples, grain_rows(agents * width), [=](int64_t begin, int64_t end) {
    for (int64_t s = begin; s < end; ++s) {
      float* ms = mp + s * groups * width;
      std::fill(ms, ms + groups * width, -std::numeric_limits<float>::infinity());
      const float* ps = pp + s * agents * 2;
      for (int64_t a = 0; a < agents; ++a) {
        const float x = ps[2 * a], y = ps[2 * a + 1];
        float* __restrict m = ms + ag[a] * width;
        for (int64_t k = 0; k < width; ++k) m[k] = std::max(m[k], x * w[k] + y * w[width + k]);
      }
      for (int64_t h = 0; h < streams; ++h) {
        const float* __restrict m = ms + sg[h] * width;
        float* __restrict dst = out + s * ss + h * hs;
        const float* __restrict c = co + h * e;
        if (use_bump) {
          for (int64_t k = 0; k < e; ++k) dst[k] = bump(m[k] - c[k], limit);
        } else {
          for (int64_t k = 0; k < e; ++k) dst[k] = m[k] - c[k];
        }
      }
    }
  });
}

// One agent's feature (starnet.agent_feature): f = bump(crowd - (x, y) W1') [F], times its
// fade exp(max(-mean(d^2) / 2, -40)) of d unclamped where `gated`; w = W1'^T [2, F]. -> f in out.
inline void agent_feature_row(const float* __restrict crowd, float x, float y,
                              const float* __restrict w, int64_t width, bool gated, float limit,
                              float* __restrict out) {
  float sq = 0.0f;
#pragma omp simd reduction(+ : sq)
  for (int64_t k = 0; k < width; ++k) {
    out[k] = crowd[k] - (x * w[k] + y * w[width + k]);
    sq += out[k] * out[k];
  }
  float fade = 1.0f;
  if (gated) {
    const float exponent = -0.5f * sq / static_cast<float>(width);
    fade = exp_approx(exponent < -40.0f ? -40.0f : exponent);
  }
  for (int64_t k = 0; k < width; ++k) out[k] = bump(out[k], limit) * fade;
}

// The per-agent interaction's operand columns: for row r (sample s, agent a, stream
// row_stream[r] into r_msg), d = crowd_f - p_r W1' [F], crowd_f = both_max[s, agent_group[a],
// offset:]; fade = exp(max(-mean(d^2) / 2, -40)) if `gated` (of d unclamped), d = bump(d)
// (* fade); out[r] = d * r_msg[row_stream[r]]. p [R, 2]; agent_embed_t [2, F]; r_msg
// [S * H, F]; out [R, F] any row stride.
void agent_feature(const torch::Tensor& p, const torch::Tensor& agent_embed_t,
                   const torch::Tensor& both_max, int64_t offset,
                   const torch::Tensor& agent_group, const torch::Tensor& r_msg,
                   const torch::Tensor& row_stream, torch::Tensor out, bool gated,
                   double bump_limit) {
  check_points_and_embedding(p, agent_embed_t, "agent_embed_t");
  check_f32(both_max, "both_max", 3);
  check_f32(r_msg, "r_msg", 2);
  check_f32(out, "out", 2);
  check_index(agent_group, "agent_group", both_max.size(1));
  check_index(row_stream, "row_stream", r_msg.size(0));
  const int64_t rows = p.size(0), width = agent_embed_t.size(1), samples = both_max.size(0);
  const int64_t agents = agent_group.size(0), groups = both_max.size(1);
  TORCH_CHECK(out.size(0) == rows && out.size(1) == width && r_msg.size(1) == width &&
                  r_msg.is_contiguous() && row_stream.size(0) == rows &&
                  both_max.size(2) == offset + width && both_max.is_contiguous() &&
                  rows == samples * agents,
              "agent_feature: shapes p ", p.sizes(), ", out ", out.sizes(), ", r_msg ",
              r_msg.sizes(), ", both_max ", both_max.sizes());
  const float* pp = p.data_ptr<float>();
  const float* w = agent_embed_t.data_ptr<float>();
  const float* mp = both_max.data_ptr<float>();
  const int64_t* ag = agent_group.data_ptr<int64_t>();
  const float* rm = r_msg.data_ptr<float>();
  const int64_t* rs = row_stream.data_ptr<int64_t>();
  float* op = out.data_ptr<float>();
  const int64_t os = out.stride(0), bw = offset + width;
  const float limit = static_cast<float>(bump_limit);
  at::parallel_for(0, rows, grain_rows(2 * width), [=](int64_t begin, int64_t end) {
    std::vector<float> d(width);
    for (int64_t r = begin; r < end; ++r) {
      const int64_t s = r / agents, a = r - s * agents;
      const float* __restrict cf = mp + (s * groups + ag[a]) * bw + offset;
      const float* __restrict msg = rm + rs[r] * width;
      float* __restrict dst = op + r * os;
      agent_feature_row(cf, pp[2 * r], pp[2 * r + 1], w, width, gated, limit, d.data());
      for (int64_t k = 0; k < width; ++k) dst[k] = d[k] * msg[k];
    }
  });
}

// agent_feature "local" (starnet.local_feature) over one crowd whose agents are its members:
// f_a = max(0, max_i relu(W [d / R, dv] + b) (1 - |d|^2 / R^2)^2) over the members i != a
// within R of a, d = p_i - p_a, dv = v_i - v_a. pos [M, 2] the members' positions, vel [M, 2]
// their displacements (all 0: a row at its stream's first tick); wt = W^T [4, F], b [F].
// -> out [M, F] (row stride os).
//
// Linear in M: members go into buckets by their cell of side R (a hash of the cell: 2 M
// buckets, at least 16, whatever the crowd's extent), and an agent reads the buckets of the
// 3 x 3 cells around its own (anyone within R is in one of them; a bucket two cells share is
// read twice, which a max does not see). The displacement term W_v dv = e_i - e_a with e = W_v v
// per member (displacements are small: no cancellation), the position term per pair from d
// itself (a per-member W_p p would cancel to float32's rounding of the scene's extent).
struct LocalScratch {
  std::vector<float> e, g;
  std::vector<int64_t> cell;
  std::vector<int32_t> start, fill, order;
};

inline uint32_t cell_bucket(int64_t ix, int64_t iy, uint32_t mask) {
  const uint64_t h = static_cast<uint64_t>(ix) * 0x9E3779B97F4A7C15ull ^
                     static_cast<uint64_t>(iy) * 0xC2B2AE3D27D4EB4Full;
  return static_cast<uint32_t>(h >> 32) & mask;
}

void local_crowd(const float* __restrict pos, const float* __restrict vel, int64_t m,
                 const float* __restrict wt, const float* __restrict b, int64_t width,
                 float radius, float* out, int64_t os, LocalScratch& scratch) {
  for (int64_t a = 0; a < m; ++a) std::fill(out + a * os, out + a * os + width, 0.0f);
  if (m < 2) return;
  const float inv_r = 1.0f / radius, r2 = radius * radius;
  const float *w0 = wt, *w1 = wt + width, *w2 = wt + 2 * width, *w3 = wt + 3 * width;
  scratch.e.resize(m * width);
  scratch.g.resize(width);
  float* e = scratch.e.data();
  for (int64_t i = 0; i < m; ++i) {
    const float vx = vel[2 * i], vy = vel[2 * i + 1];
    float* ei = e + i * width;
    for (int64_t k = 0; k < width; ++k) ei[k] = vx * w2[k] + vy * w3[k];
  }
  uint32_t buckets = 16;
  while (buckets < 2 * m) buckets *= 2;
  const uint32_t mask = buckets - 1;
  scratch.cell.resize(2 * m);
  scratch.start.assign(buckets + 1, 0);
  scratch.order.resize(m);
  int64_t* cell = scratch.cell.data();
  int32_t* start = scratch.start.data();
  for (int64_t i = 0; i < m; ++i) {
    cell[2 * i] = static_cast<int64_t>(std::floor(pos[2 * i] * inv_r));
    cell[2 * i + 1] = static_cast<int64_t>(std::floor(pos[2 * i + 1] * inv_r));
    ++start[cell_bucket(cell[2 * i], cell[2 * i + 1], mask) + 1];
  }
  for (uint32_t k = 0; k < buckets; ++k) start[k + 1] += start[k];
  scratch.fill.assign(start, start + buckets);
  for (int64_t i = 0; i < m; ++i)
    scratch.order[scratch.fill[cell_bucket(cell[2 * i], cell[2 * i + 1], mask)]++] =
        static_cast<int32_t>(i);
  const int32_t* order = scratch.order.data();
  float* g = scratch.g.data();
  for (int64_t a = 0; a < m; ++a) {
    const float px = pos[2 * a], py = pos[2 * a + 1];
    const float vx = vel[2 * a], vy = vel[2 * a + 1];
    for (int64_t k = 0; k < width; ++k) g[k] = b[k] - (vx * w2[k] + vy * w3[k]);
    float* __restrict f = out + a * os;
    for (int64_t dx = -1; dx <= 1; ++dx)
      for (int64_t dy = -1; dy <= 1; ++dy) {
        const uint32_t bk = cell_bucket(cell[2 * a] + dx, cell[2 * a + 1] + dy, mask);
        for (int32_t j = start[bk]; j < start[bk + 1]; ++j) {
          const int64_t i = order[j];
          const float ddx = pos[2 * i] - px, ddy = pos[2 * i + 1] - py;
          const float d2 = ddx * ddx + ddy * ddy;
          if (i == a || !(d2 < r2)) continue;
          float fade = 1.0f - d2 / r2;
          fade *= fade;
          const float x = ddx * inv_r, y = ddy * inv_r;
          const float* __restrict ei = e + i * width;
          for (int64_t k = 0; k < width; ++k)
            f[k] = std::max(f[k], std::max(0.0f, x * w0[k] + y * w1[k] + ei[k] + g[k]) * fade);
        }
      }
  }
}

// The local feature's operand columns of a rollout step: for each sample of p [S * A, 2]
// (sample-major) and each crowd (agent_group [A], non-decreasing: a crowd's agents are
// contiguous), f = local_crowd of its agents at positions p moving by world_step [S * A, 2];
// out[r] = f_r * r_msg[row_stream[r]] (out [S * A, F] any row stride, r_msg [S * H, F]).
void local_feature_step(const torch::Tensor& p, const torch::Tensor& world_step,
                        const torch::Tensor& agent_group, const torch::Tensor& local_w,
                        const torch::Tensor& local_b, double radius, const torch::Tensor& r_msg,
                        const torch::Tensor& row_stream, torch::Tensor out,
                        LocalScratch& scratch) {
  const int64_t agents = agent_group.size(0), rows = p.size(0), width = local_w.size(1);
  TORCH_CHECK(local_w.is_contiguous() && local_w.size(0) == 4 && local_b.is_contiguous() &&
                  local_b.numel() == width && local_b.scalar_type() == torch::kFloat32 &&
                  local_w.scalar_type() == torch::kFloat32 && r_msg.is_contiguous() &&
                  r_msg.size(1) == width &&
                  out.size(0) == rows && out.size(1) == width && agents > 0 &&
                  rows % agents == 0 && world_step.is_contiguous() && p.is_contiguous() &&
                  world_step.size(0) == rows,
              "local_feature_step: p ", p.sizes(), ", out ", out.sizes(), ", W^T ",
              local_w.sizes(), ", r_msg ", r_msg.sizes());
  const int64_t* ag = agent_group.data_ptr<int64_t>();
  const int64_t* rs = row_stream.data_ptr<int64_t>();
  const float *pp = p.data_ptr<float>(), *vp = world_step.data_ptr<float>();
  const float *wt = local_w.data_ptr<float>(), *bp = local_b.data_ptr<float>();
  const float* rm = r_msg.data_ptr<float>();
  float* op = out.data_ptr<float>();
  const int64_t os = out.stride(0);
  for (int64_t s = 0; s < rows / agents; ++s) {
    for (int64_t a0 = 0; a0 < agents;) {
      int64_t a1 = a0 + 1;
      while (a1 < agents && ag[a1] == ag[a0]) ++a1;
      const int64_t r0 = s * agents + a0;
      local_crowd(pp + 2 * r0, vp + 2 * r0, a1 - a0, wt, bp, width,
                  static_cast<float>(radius), op + r0 * os, os, scratch);
      a0 = a1;
    }
  }
  for (int64_t r = 0; r < rows; ++r) {
    float* __restrict dst = op + r * os;
    const float* __restrict msg = rm + rs[r] * width;
    for (int64_t k = 0; k < width; ++k) dst[k] *= msg[k];
  }
}

// decoder_frame "heading" (starnet.heading_frame and to_frame): for each agent's last
// displacement dp [A, 2], its frame f = v (cos a, sin a), a its direction ((1, 0) where dp =
// 0), v = max(|dp|, min_speed); -> (f repeated for `samples` sample-major rows [S * A, 2],
// dp in its frame (f . dp, f x dp) / v^2 [A, 2]).
std::tuple<torch::Tensor, torch::Tensor> heading_frame(const torch::Tensor& dp,
                                                       double min_speed, int64_t samples) {
  check_f32(dp, "dp", 2);
  TORCH_CHECK(dp.is_contiguous() && dp.size(1) == 2, "dp: expected a contiguous [A, 2]");
  const int64_t agents = dp.size(0);
  torch::Tensor frame = at::empty({samples * agents, 2}, dp.options());
  torch::Tensor local = at::empty({agents, 2}, dp.options());
  const float* d = dp.data_ptr<float>();
  float* f = frame.data_ptr<float>();
  float* l = local.data_ptr<float>();
  const float floor_speed = static_cast<float>(min_speed);
  for (int64_t a = 0; a < agents; ++a) {
    const float x = d[2 * a], y = d[2 * a + 1];
    const float speed = std::sqrt(x * x + y * y);
    float ux = 1.0f, uy = 0.0f;
    if (speed > 1e-9f) {
      ux = x / speed;
      uy = y / speed;
    }
    const float v = std::max(speed, floor_speed);
    const float fx = ux * v, fy = uy * v;
    const float scale = 1.0f / (fx * fx + fy * fy);
    l[2 * a] = (fx * x + fy * y) * scale;
    l[2 * a + 1] = (fx * y - fy * x) * scale;
    for (int64_t s = 0; s < samples; ++s) {
      f[2 * (s * agents + a)] = fx;
      f[2 * (s * agents + a) + 1] = fy;
    }
  }
  return {frame, local};
}

// the stream term's operands as a StreamTerm for `rows` gate rows (empty where `wanted` is
// false)
StreamTerm stream_term_of(const torch::Tensor& u, const torch::Tensor& stream_gates,
                          const torch::Tensor& row_stream, int64_t rows, bool wanted) {
  if (!wanted) return {};
  check_f32(u, "u", 2);
  check_f32(stream_gates, "stream_gates", 2);
  TORCH_CHECK(stream_gates.is_contiguous() && stream_gates.size(1) % 2 == 0 &&
                  u.size(0) == rows && row_stream.size(0) == rows,
              "stream term: u ", u.sizes(), ", stream_gates ", stream_gates.sizes(),
              ", row_stream ", row_stream.sizes());
  check_index(row_stream, "row_stream", stream_gates.size(0));
  return {u.data_ptr<float>(), u.stride(0), stream_gates.data_ptr<float>(),
          row_stream.data_ptr<int64_t>(), stream_gates.size(1) / 2};
}

// A decoder step's activation (activate_rows) of gates [R, 4 Hd] into c and h, with base [R,
// 4 Hd] and the stream term added where asked, h also into h_low (low: a bfloat16 operand)
void activate_step(bool low, bool with_base, bool with_stream, const torch::Tensor& gates,
                   const torch::Tensor& base, torch::Tensor c, torch::Tensor h, uint16_t* h_low,
                   int64_t ls, const StreamTerm& stream) {
  const int64_t rows = gates.size(0), hd = c.size(1);
  TORCH_CHECK(gates.size(1) == 4 * hd && c.size(0) == rows && h.size(0) == rows &&
                  (!with_base || (base.size(0) == rows && base.size(1) == 4 * hd)) &&
                  (!with_stream || stream.width == 4 * hd),
              "decode: gates ", gates.sizes(), ", base ", base.sizes(), ", c ", c.sizes());
  const float* gp = gates.data_ptr<float>();
  const float* bp = with_base ? base.data_ptr<float>() : nullptr;
  const int64_t gs = gates.stride(0), bs = with_base ? base.stride(0) : 0;
  float* cp = c.data_ptr<float>();
  float* hp = h.data_ptr<float>();
  const int64_t cs = c.stride(0), hs = h.stride(0);
  const auto run = [&](auto base_tag, auto low_tag, auto stream_tag) {
    activate_rows<decltype(base_tag)::value, decltype(low_tag)::value,
                  decltype(stream_tag)::value>(gp, gs, bp, bs, cp, cs, hp, hs, h_low, ls, rows,
                                               hd, stream);
  };
  using T = std::true_type;
  using F = std::false_type;
  if (low) {
    if (with_base) with_stream ? run(T{}, T{}, T{}) : run(T{}, T{}, F{});
    else with_stream ? run(F{}, T{}, T{}) : run(F{}, T{}, F{});
  } else {
    if (with_base) with_stream ? run(T{}, F{}, T{}) : run(T{}, F{}, F{});
    else with_stream ? run(F{}, F{}, T{}) : run(F{}, F{}, F{});
  }
}

// A whole rollout's steps 1..T after the first step's gates (FusedRollout._chunk's loop, the
// same stages in the same order), run by `rollout` below, so that a small crowd's 30-odd ops
// a step cost C++ calls, not Python ones. The float32 step GEMM is `gemm_product` (its base
// added by the activation), the other float32 GEMMs `gemm`; the bfloat16 step GEMM is MKL's
// with a float32 product where there is one, else ATen's.
//
// Decoder: xh [R, U + Hd] = (u term | h) the step GEMM's operand, c [R, Hd], gates [R, 4Hd]
// holding step 1's pre-activations, base [R, 4Hd], step_w [U + Hd, 4Hd]; step_low (optional):
// step_w in a low precision, the GEMM then multiplying h alone (xh = h) with row_gates_t
// (optional) [U, 4Hd] adding u_msg [R, U] apart. u [R, 2] (a view of xh or u_msg) gets
// p - row_origin after every step but the last. Head: head_w [2, Hd], head_b [2], frame
// (optional) [R, 2]; p0 [R, 2] the last observed positions; out [T, R, 2] the predictions.
// Hub (hub_w defined): hub_xh [S * H, E + Hh] (pooled | h), hub_c [S * H, Hh], hub_gates
// [S * H, 4Hh], hub_w, hub_b; pool_t [2, E (+ F)], agent_group [A], stream_group [H],
// crowd_origin [H, E], crowd_max [S, G, E (+ F)], use_bump. Then either per agent (msg_w
// [Hh, F], msg_b [F], r_msg [S * H, F], agent_embed_t [2, F], feature_out [R, F], gated; with
// `local` the local feature's W^T [4, F] as agent_embed_t, its local_b [F] and radius) or
// by stream (msg_w [Hh, 8Hd], msg_b [8Hd], r_msg = the stream gates [S * H, 8Hd], added to
// the gates each step); row_stream [R] each row's index into S * H.
void decode(torch::Tensor xh, torch::Tensor c, torch::Tensor gates, const torch::Tensor& base,
            const torch::Tensor& step_w, const c10::optional<torch::Tensor>& step_low,
            const c10::optional<torch::Tensor>& row_gates_t, const torch::Tensor& u_msg,
            torch::Tensor u, const torch::Tensor& head_w, const torch::Tensor& head_b,
            const c10::optional<torch::Tensor>& frame, const torch::Tensor& p0,
            torch::Tensor out, const torch::Tensor& row_origin,
            const c10::optional<torch::Tensor>& hub_w, const torch::Tensor& hub_b,
            torch::Tensor hub_xh, torch::Tensor hub_c, torch::Tensor hub_gates,
            const torch::Tensor& pool_t, const torch::Tensor& agent_group,
            const torch::Tensor& stream_group, const torch::Tensor& crowd_origin,
            torch::Tensor crowd_max, bool use_bump, bool per_agent, const torch::Tensor& msg_w,
            const torch::Tensor& msg_b, torch::Tensor r_msg,
            const torch::Tensor& agent_embed_t, torch::Tensor feature_out, bool gated,
            const torch::Tensor& row_stream, double bump_limit, bool local,
            const torch::Tensor& local_b, double radius) {
  check_f32(out, "out", 3);
  const int64_t steps = out.size(0), hd = c.size(1);
  const bool has_hub = hub_w.has_value();
  const torch::Tensor h = xh.narrow(1, xh.size(1) - hd, hd);
  // a bfloat16 step GEMM: MKL's with a float32 product where there is one (its operand h_low
  // written by each step's activation, base added by the next one's), else ATen's
  const Bf16GemmF32 low_gemm = step_low ? bf16_gemm() : nullptr;
  torch::Tensor xh_low, gates_low;
  if (step_low) {
    TORCH_CHECK(step_low->is_contiguous() && step_low->size(0) == xh.size(1) &&
                    step_low->size(1) == gates.size(1) && xh.size(1) == hd,
                "decode: step_low ", step_low->sizes(), ", xh ", xh.sizes(),
                " (a low-precision step GEMM multiplies h alone)");
    TORCH_CHECK(!low_gemm || step_low->scalar_type() == at::kBFloat16,
                "decode: MKL's low-precision step GEMM is bfloat16's, step_low is ",
                step_low->scalar_type());
    xh_low = at::empty({xh.size(0), xh.size(1)}, step_low->options());
    if (!low_gemm) gates_low = at::empty_like(gates, step_low->options());
  }
  const int64_t rows = gates.size(0);
  uint16_t* const low_p = low_gemm ? reinterpret_cast<uint16_t*>(xh_low.data_ptr()) : nullptr;
  torch::Tensor hub_h, pooled;
  if (has_hub) {
    const int64_t hh = hub_c.size(1), e = hub_xh.size(1) - hh;
    const int64_t samples = crowd_max.size(0), streams = crowd_origin.size(0);
    hub_h = hub_xh.narrow(1, e, hh);
    pooled = hub_xh.view({samples, streams, e + hh}).narrow(2, 0, e);
  }
  // the default interaction's stream term, added by the activation (StreamTerm): its
  // operands, checked once here, are the same buffers every step
  const bool stream_in_step = has_hub && !per_agent;
  const StreamTerm stream = stream_term_of(u, r_msg, row_stream, rows, stream_in_step);
  // gemm_product's base: the float32 step's (a bfloat16 step has its own GEMM)
  const torch::Tensor zeros =
      step_low ? torch::Tensor() : at::zeros({gates.size(1)}, gates.options());
  torch::Tensor p = p0;
  // agent_feature "local": each step's displacements in the world, its members' and agents'
  const torch::Tensor world_step = at::empty({local ? rows : 0, 2}, p0.options());
  LocalScratch local_scratch;  // its buffers, reused by every step
  for (int64_t j = 0; j < steps; ++j) {
    const bool last = j + 1 == steps;
    if (j > 0) {
      if (low_gemm) {  // gates = h_low step_low in float32; base is added as they activate
        bf16_mm_into(low_gemm, rows, gates.size(1), hd, low_p,
                     reinterpret_cast<const uint16_t*>(step_low->data_ptr()),
                     gates.data_ptr<float>(), gates.stride(0));
      } else if (step_low) {  // ATen's: operand and product in low precision, widened as added
        xh_low.copy_(xh);
        at::mm_out(gates_low, xh_low, *step_low);
        at::add_out(gates, base, gates_low);
      } else {  // base added as they activate
        gemm_product(gates, zeros, xh, step_w);
      }
      if (row_gates_t && !stream_in_step) gemm(gates, gates, u_msg, *row_gates_t);
    }
    // step 1's gates hold their whole pre-activations; a later step's, but the base (where
    // the step's own GEMM wrote them) and the stream term, added here
    const bool with_base = j > 0 && !(step_low && !low_gemm);
    const bool with_stream = j > 0 && stream_in_step;
    activate_step(low_gemm != nullptr, with_base, with_stream, gates, base, c, h, low_p, hd,
                  stream);
    torch::Tensor p_next = out.select(0, j);
    head_step(h, head_w, head_b, frame, p, p_next,
              last ? c10::optional<torch::Tensor>() : c10::optional<torch::Tensor>(u),
              row_origin,
              local ? c10::optional<torch::Tensor>(world_step) : c10::nullopt);
    p = p_next;
    if (last || !has_hub) continue;
    crowd_pool(p, pool_t, agent_group, stream_group, crowd_origin, pooled, crowd_max, use_bump,
               bump_limit);
    gemm(hub_gates, hub_b, hub_xh, *hub_w);
    lstm_activate(hub_gates, hub_c, hub_h);
    gemm(r_msg, msg_b, hub_h, msg_w);
    if (local) {
      local_feature_step(p, world_step, agent_group, agent_embed_t, local_b, radius, r_msg,
                         row_stream, feature_out, local_scratch);
    } else if (per_agent) {
      agent_feature(p, agent_embed_t, crowd_max, crowd_origin.size(1), agent_group, r_msg,
                    row_stream, feature_out, gated, bump_limit);
    }
  }
}

// What a native rollout reads of the model: FusedRollout's layout, handed over once per layout
// (model/fused.py) rather than as some thirty arguments of every call.
//
// Decoder: first_w [E + 2 + Hd, 4Hd] (step 1's unfolded weights: q | dp | h), first_shift
// [4Hd], constant_w [Z, 4Hd] (the noise's), step_bias [4Hd], step_w [U + Hd, 4Hd] (the steps
// after the first: the u term's rows on h's where row_width U > 0 and there is no step_low),
// step_low (optional) the step GEMM in a lower precision, row_gates (optional) [U, 4Hd] the u
// term's weights apart; head_w [2, Hd], head_b [2]; heading, min_speed: decoder_frame
// "heading". Hub (hub_w defined): hub_w [E + Hh, 4Hh], hub_b, crowd_embed_t [2, E], pool_t
// [2, E (+ F)], msg_w / msg_b (r' or the stream gates, as `decode`), agent_embed_t [2, F];
// bump, per_agent, gated, bump_limit; local (agent_embed_t the local feature's W^T [4, F]),
// local_b [F], radius.
struct RolloutWeights {
  torch::Tensor first_w, first_shift, constant_w, step_bias, step_w;
  c10::optional<torch::Tensor> step_low, row_gates;
  int64_t row_width;
  torch::Tensor head_w, head_b;
  bool heading;
  double min_speed;
  c10::optional<torch::Tensor> hub_w;
  torch::Tensor hub_b, crowd_embed_t, pool_t, msg_w, msg_b, agent_embed_t;
  bool bump, per_agent, gated;
  double bump_limit;
  bool local;  // agent_feature "local": agent_embed_t is its W^T [4, F]
  torch::Tensor local_b;
  double radius;
};

// rows [A, W] (contiguous rows) -> [S * A, W], the block repeated for each sample (sample-major)
torch::Tensor repeat_rows(const torch::Tensor& x, int64_t samples) {
  const int64_t agents = x.size(0), width = x.size(1);
  TORCH_CHECK(x.stride(1) == 1, "repeat_rows: the rows must be contiguous");
  torch::Tensor out = at::empty({samples * agents, width}, x.options());
  const float* src = x.data_ptr<float>();
  float* dst = out.data_ptr<float>();
  for (int64_t s = 0; s < samples; ++s)
    for (int64_t a = 0; a < agents; ++a)
      std::memcpy(dst + (s * agents + a) * width, src + a * x.stride(0), width * sizeof(float));
  return out;
}

// A whole rollout chunk (FusedRollout._chunk: its set-up, then `decode`) in one call: out [T,
// S, A, 2] (a slice over samples of the rollout's output: each step's rows contiguous) from the
// decoded agents' q [A, E], dp [A, 2], encoder state enc_h / enc_c [A, Hd], positions pos [A,
// 2], host origins [A, 2] and z [S, A, Z]; with a hub, its state hub_h / hub_c [H, Hh], the
// streams' origins [H, 2], agent_stream [A], stream_group [H] and agent_group [A] into
// `groups` crowds.
void rollout(const RolloutWeights& w, torch::Tensor out, const torch::Tensor& q,
             const torch::Tensor& dp_in, const torch::Tensor& enc_h, const torch::Tensor& enc_c,
             const torch::Tensor& pos, const torch::Tensor& host_origin, const torch::Tensor& z,
             const c10::optional<torch::Tensor>& hub_h0,
             const c10::optional<torch::Tensor>& hub_c0, const torch::Tensor& origin,
             const torch::Tensor& agent_stream, const torch::Tensor& stream_group,
             const torch::Tensor& agent_group, int64_t groups) {
  check_f32(out, "out", 4);
  for (const torch::Tensor* t : {&q, &dp_in, &enc_h, &enc_c, &pos, &host_origin})
    check_f32(*t, "q / dp / h / c / pos / host_origin", 2);
  check_f32(z, "z", 3);
  const int64_t agents = q.size(0), samples = z.size(0), rows = samples * agents;
  const int64_t e = q.size(1), hd = enc_h.size(1), zdim = z.size(2), steps = out.size(0);
  const bool has_hub = w.hub_w.has_value();
  TORCH_CHECK(has_hub == hub_h0.has_value() && has_hub == hub_c0.has_value(),
              "rollout: a hub state comes with a hub's weights, and only with them");
  for (const torch::Tensor* t : {&dp_in, &enc_h, &enc_c, &pos, &host_origin})
    TORCH_CHECK(t->size(0) == agents, "rollout: expected ", agents, " agents' rows, got ",
                t->sizes());
  TORCH_CHECK(z.is_contiguous() && z.size(1) == agents && out.size(1) == samples &&
                  out.size(2) == agents && out.size(3) == 2 && dp_in.size(1) == 2 &&
                  pos.size(1) == 2 && host_origin.size(1) == 2 && enc_c.size(1) == hd,
              "rollout: z ", z.sizes(), ", out ", out.sizes(), ", q ", q.sizes(), ", h ",
              enc_h.sizes(), ", c ", enc_c.sizes());
  TORCH_CHECK(w.first_w.size(0) == e + 2 + hd && w.constant_w.size(0) == zdim,
              "rollout: the weights are of another model (first step ", w.first_w.sizes(),
              ", noise ", w.constant_w.sizes(), ") than q ", q.sizes(), " / h ", enc_h.sizes(),
              " / z ", z.sizes());
  const auto opts = q.options();
  // decoder_frame "heading": dp in each agent's frame, the frame for every row
  torch::Tensor dp = dp_in.contiguous();
  c10::optional<torch::Tensor> frame;
  if (w.heading) std::tie(frame, dp) = heading_frame(dp, w.min_speed, samples);
  // step 1 reads the observed q, dp and h, the same for every sample: one GEMM over the agents
  torch::Tensor first_in = at::empty({agents, e + 2 + hd}, opts);  // [A, q | dp | h]
  {
    float* fi = first_in.data_ptr<float>();
    const float *qp = q.data_ptr<float>(), *dpp = dp.data_ptr<float>();
    const float* hp = enc_h.data_ptr<float>();
    for (int64_t a = 0; a < agents; ++a) {
      float* row = fi + a * (e + 2 + hd);
      std::memcpy(row, qp + a * q.stride(0), e * sizeof(float));
      row[e] = dpp[2 * a];
      row[e + 1] = dpp[2 * a + 1];
      std::memcpy(row + e + 2, hp + a * enc_h.stride(0), hd * sizeof(float));
    }
  }
  torch::Tensor first = at::empty({agents, 4 * hd}, opts);
  gemm(first, w.first_shift, first_in, w.first_w);
  // [R, 4Hd]: the noise's share, both biases and the folded dp's bias, once per rollout
  torch::Tensor base = at::empty({rows, 4 * hd}, opts);
  gemm(base, w.step_bias, z.view({rows, zdim}), w.constant_w);
  torch::Tensor gates = at::empty({rows, 4 * hd}, opts);  // step 1's: base + first
  {
    const float *bp = base.data_ptr<float>(), *fp = first.data_ptr<float>();
    float* gp = gates.data_ptr<float>();
    for (int64_t r = 0; r < rows; ++r) {
      const float* __restrict b = bp + r * 4 * hd;
      const float* __restrict f = fp + (r % agents) * 4 * hd;
      float* __restrict g = gp + r * 4 * hd;
      for (int64_t k = 0; k < 4 * hd; ++k) g[k] = b[k] + f[k];
    }
  }
  // the u term shares the step GEMM as the leading columns of its operand [u term | h], or
  // (a stream term, a lower-precision step GEMM) has a buffer of its own
  const bool folded = w.row_width > 0 && !w.step_low;
  torch::Tensor xh, u_msg;
  if (folded) {
    xh = at::empty({rows, w.row_width + hd}, opts);
    u_msg = xh.narrow(1, 0, w.row_width);
  } else {
    xh = at::empty({rows, hd}, opts);
    u_msg = at::empty({rows, std::max<int64_t>(2, w.row_width)}, opts);
  }
  torch::Tensor c = repeat_rows(enc_c, samples);
  torch::Tensor row_origin = repeat_rows(host_origin, samples);
  torch::Tensor p0 = repeat_rows(pos, samples);
  const torch::Tensor none = at::empty({0}, opts);
  torch::Tensor hub_xh = none, hub_c = none, hub_gates = none, crowd_origin = none;
  torch::Tensor crowd_max = none, r_msg = none, row_stream = at::empty({0}, opts.dtype(at::kLong));
  if (has_hub) {
    check_f32(*hub_h0, "hub_h", 2);
    check_f32(origin, "origin", 2);
    const int64_t streams = hub_h0->size(0), hh = hub_h0->size(1);
    TORCH_CHECK(hub_c0->sizes() == hub_h0->sizes() && origin.size(0) == streams &&
                    origin.size(1) == 2 && w.hub_w->size(0) == e + hh,
                "rollout: hub ", hub_h0->sizes(), " / ", hub_c0->sizes(), ", origin ",
                origin.sizes(), ", hub weights ", w.hub_w->sizes());
    check_index(agent_stream, "agent_stream", streams);
    TORCH_CHECK(agent_stream.size(0) == agents, "agent_stream: expected ", agents, " entries");
    if (w.local) {  // local_feature_step reads each crowd as one run of agents
      check_index(agent_group, "agent_group", groups);
      const int64_t* ag = agent_group.data_ptr<int64_t>();
      for (int64_t a = 1; a < agents; ++a)
        TORCH_CHECK(ag[a] >= ag[a - 1], "rollout: agent_group must be non-decreasing");
    }
    TORCH_CHECK(w.crowd_embed_t.is_contiguous() && w.crowd_embed_t.size(0) == 2 &&
                    w.crowd_embed_t.size(1) == e,
                "rollout: crowd_embed_t ", w.crowd_embed_t.sizes(), ", expected [2, ", e, "]");
    hub_xh = at::empty({samples * streams, e + hh}, opts);  // [S H, pooled | h]
    hub_xh.narrow(1, e, hh).view({samples, streams, hh}).copy_(hub_h0->unsqueeze(0));
    hub_c = repeat_rows(hub_c0->contiguous(), samples);
    hub_gates = at::empty({samples * streams, 4 * hh}, opts);
    crowd_origin = at::empty({streams, e}, opts);  // W1 c per stream (eq. 1 + 4)
    const float *op = origin.data_ptr<float>(), *w1 = w.crowd_embed_t.data_ptr<float>();
    float* co = crowd_origin.data_ptr<float>();
    for (int64_t l = 0; l < streams; ++l)
      for (int64_t k = 0; k < e; ++k)
        co[l * e + k] = op[l * origin.stride(0)] * w1[k] + op[l * origin.stride(0) + 1] * w1[e + k];
    crowd_max = at::empty({samples, groups, w.pool_t.size(1)}, opts);
    r_msg = at::empty({samples * streams, w.msg_w.size(1)}, opts);
    row_stream = at::empty({rows}, opts.dtype(at::kLong));  // each row's index into S H
    int64_t* rs = row_stream.data_ptr<int64_t>();
    const int64_t* as = agent_stream.data_ptr<int64_t>();
    for (int64_t s = 0; s < samples; ++s)
      for (int64_t a = 0; a < agents; ++a) rs[s * agents + a] = s * streams + as[a];
  }
  // Samples are independent during a rollout: each thread runs the whole rollout of its own
  // samples (rows s * A + a, hub rows s * H + h), one parallel region a chunk where a region
  // per stage and step had the threads meet some hundred times a tick (py-spy: at N = 100
  // about 30 % of the caller's samples, at N = 10 45 %, were in libgomp's barrier). The
  // stages' own parallel_for's run inline in it. (By reference: the body is calls, no loop
  // the vectoriser must see through.)
  const torch::Tensor out_rows = out.view({steps, rows, 2});
  const int64_t streams = has_hub ? hub_h0->size(0) : 0;
  // the caller's thread-local state (inference mode: the views below are of inference
  // tensors) in the pool's threads too; parallel_for does not carry it
  const at::ThreadLocalState caller;
  // A grain of 16 rows (ATen splits the samples evenly over the threads): even one person's 20
  // samples run as two parts of 10. Measured (AMX Xeon, 2 threads, hot ticks, each size's
  // ticks alternating between the two grains) against 256 rows: N = 1 0.89 x, N = 2 0.73 x,
  // N = 5 0.63 x, N = 10 0.76 x (models/best.pt: 1.00, 0.71, 0.66, 0.77 x); N = 20 to 100 the
  // same (split before too). A tick after idle finds the other thread's core asleep and waits
  // for its whole half (an earlier build, N = 10 at 2.5 Hz: 15-18 ms split, 10-14 not): the
  // daemon runs such a small cold tick on one thread (DaemonConfig.cold_one_thread_below).
  const int64_t grain = std::max<int64_t>(1, 16 / std::max<int64_t>(agents, 1));
  at::parallel_for(0, samples, grain, [&](int64_t s0, int64_t s1) {
    const at::ThreadLocalStateGuard same_state(caller);
    const int64_t r0 = s0 * agents, count = (s1 - s0) * agents;
    const auto rows_of = [&](const torch::Tensor& t) { return t.narrow(0, r0, count); };
    const auto hub_rows = [&](const torch::Tensor& t) {
      return has_hub ? t.narrow(0, s0 * streams, (s1 - s0) * streams) : t;
    };
    const torch::Tensor part_u_msg = rows_of(u_msg);
    decode(rows_of(xh), rows_of(c), rows_of(gates), rows_of(base), w.step_w, w.step_low,
           folded ? c10::optional<torch::Tensor>() : w.row_gates, part_u_msg,
           part_u_msg.narrow(1, 0, 2), w.head_w, w.head_b,
           frame ? c10::optional<torch::Tensor>(rows_of(*frame)) : frame, rows_of(p0),
           out_rows.narrow(1, r0, count), rows_of(row_origin), w.hub_w, w.hub_b,
           hub_rows(hub_xh), hub_rows(hub_c), hub_rows(hub_gates), w.pool_t, agent_group,
           stream_group, crowd_origin, has_hub ? crowd_max.narrow(0, s0, s1 - s0) : crowd_max,
           w.bump, w.per_agent, w.msg_w, w.msg_b, hub_rows(r_msg), w.agent_embed_t,
           w.per_agent ? part_u_msg.narrow(1, 2, part_u_msg.size(1) - 2) : none, w.gated,
           has_hub ? row_stream.narrow(0, 0, count) : row_stream,  // the same for every part
           w.bump_limit, w.local, w.local_b, w.radius);
  });
}

// x[index] for contiguous rows x [R, W] and index [D], its entries in [0, R) (the caller's
// check_index)
torch::Tensor gather_rows(const torch::Tensor& x, const torch::Tensor& index) {
  const int64_t width = x.size(1), count = index.numel();
  torch::Tensor out = at::empty({count, width}, x.options());
  const int64_t* ip = index.data_ptr<int64_t>();
  const float* src = x.data_ptr<float>();
  float* dst = out.data_ptr<float>();
  for (int64_t d = 0; d < count; ++d)
    std::memcpy(dst + d * width, src + ip[d] * width, width * sizeof(float));
  return out;
}

// One tick of the streaming engine's hub and encoder for one scene (engine/streaming.py
// SceneEngine._tick: the same steps in the same order, on the engine's own buffers), so that a
// small crowd's ~100 ATen ops a tick are one call. L hub streams (the ring of the last L
// ticks), N observed people; stream j_new starts now.
//
// Hub: hub_h, hub_c [L, Hh] (row j_new zeroed here), origin [L, 2] (row j_new := the crowd's
// mean position, 0 where N = 0); pooled = max_i p_i W1 - origin W1 (0 for an empty crowd),
// bumped where `use_bump`; the step through hub_w [E + Hh, 4Hh] (the fused layout: W2 folded
// in, gates i f o g) and hub_b; r = h W4^T + b4 into r_out [L, W] (the engine's ring row).
// Per agent (agent_embed_t [2, F] defined): agent_crowd [F] := max_i p_i W1' (-inf where
// N = 0), f_a = bump(agent_crowd - p_a W1') (* its fade where `gated`), q = u W5^T + (f_a * r)
// Wm^T with agent_out_t = Wm^T [F, E]; else q = r * (u W5^T). With `local` (agent_embed_t
// the local feature's W^T [4, F], local_b, radius; agent_crowd empty) f_a is local_crowd's over
// the N, their displacements p - last_pos; a row whose stream starts now reads every
// displacement as 0 (starnet.encode: none is in its history yet). u = p_a - o, o the row's origin
// (enc_o[slot, l] with `agent_frame`, its row j_new := p_a; else origin[l]).
// Encoder: rows (a, l) = a * L + l; dp = p_a - last_pos_a where started[l], else 0; h, c from
// enc_h / enc_c [cap, L, Hd] at slots[a] (row j_new zeroed), stepped through enc_w
// [E + 2 + Hd, 4Hd] (i f o g) and enc_b, and written back. -> (q [D, E], dp [D, 2], h [D,
// Hd], c [D, Hd], o [D, 2]) of the rows decode_rows [D] (into N L): what the rollout reads.
std::vector<torch::Tensor> encode_tick(
    const torch::Tensor& pos, const torch::Tensor& slots, const torch::Tensor& last_pos,
    int64_t j_new, const torch::Tensor& started, torch::Tensor hub_h, torch::Tensor hub_c,
    torch::Tensor origin, torch::Tensor r_out, torch::Tensor agent_crowd, torch::Tensor enc_h,
    torch::Tensor enc_c, torch::Tensor enc_o, const torch::Tensor& crowd_embed_t,
    const torch::Tensor& hub_w, const torch::Tensor& hub_b, const torch::Tensor& hub_out_t,
    const torch::Tensor& hub_out_b, const c10::optional<torch::Tensor>& agent_embed_t,
    const torch::Tensor& agent_out_t, const torch::Tensor& host_embed_t,
    const torch::Tensor& enc_w, const torch::Tensor& enc_b, bool use_bump, bool gated,
    bool agent_frame, double bump_limit, bool local, const torch::Tensor& local_b,
    double radius, const torch::Tensor& decode_rows) {
  check_points_and_embedding(pos, crowd_embed_t, "crowd_embed_t");
  check_points_and_embedding(last_pos, host_embed_t, "host_embed_t");
  for (const torch::Tensor* t : {&hub_h, &hub_c, &origin, &r_out}) check_f32(*t, "hub state", 2);
  for (const torch::Tensor* t : {&enc_h, &enc_c}) check_f32(*t, "encoder state", 3);
  const int64_t n = pos.size(0), streams = hub_h.size(0), hh = hub_h.size(1);
  const int64_t e = crowd_embed_t.size(1), width = r_out.size(1), hd = enc_h.size(2);
  const int64_t cap = enc_h.size(0);
  const bool per_agent = agent_embed_t.has_value();
  const int64_t f_width = per_agent ? agent_embed_t->size(1) : 0;
  check_index(slots, "slots", cap);
  {  // distinct: the rows below are written in parallel, one agent's slot each
    std::vector<char> taken(cap, 0);
    const int64_t* s = slots.data_ptr<int64_t>();
    for (int64_t a = 0; a < slots.numel(); ++a) {
      TORCH_CHECK(!taken[s[a]], "slots[", a, "] = ", s[a], " is another agent's too");
      taken[s[a]] = 1;
    }
  }
  TORCH_CHECK(started.scalar_type() == torch::kBool && started.is_contiguous() &&
                  started.numel() == streams,
              "started: expected a contiguous bool [", streams, "]");
  TORCH_CHECK(j_new >= 0 && j_new < streams, "j_new = ", j_new, ", expected [0, ", streams, ")");
  TORCH_CHECK(slots.size(0) == n && last_pos.size(0) == n, "slots / last_pos: expected ", n,
              " rows");
  for (const torch::Tensor* t : {&hub_h, &hub_c, &origin, &r_out, &enc_h, &enc_c})
    TORCH_CHECK(t->is_contiguous(), "the engine's state buffers must be contiguous");
  TORCH_CHECK(hub_c.size(0) == streams && hub_c.size(1) == hh && origin.size(0) == streams &&
                  origin.size(1) == 2 && r_out.size(0) == streams &&
                  enc_h.size(1) == streams && enc_c.sizes() == enc_h.sizes(),
              "encode_tick: hub ", hub_h.sizes(), " / ", hub_c.sizes(), ", origin ",
              origin.sizes(), ", r ", r_out.sizes(), ", encoder ", enc_h.sizes(), " / ",
              enc_c.sizes());
  TORCH_CHECK(hub_w.is_contiguous() && hub_w.size(0) == e + hh && hub_w.size(1) == 4 * hh &&
                  hub_out_t.is_contiguous() && hub_out_t.size(0) == hh &&
                  hub_out_t.size(1) == width && enc_w.is_contiguous() &&
                  enc_w.size(0) == e + 2 + hd && enc_w.size(1) == 4 * hd &&
                  host_embed_t.size(1) == e,
              "encode_tick: weights hub ", hub_w.sizes(), ", r ", hub_out_t.sizes(),
              ", encoder ", enc_w.sizes());
  if (local) {
    TORCH_CHECK(per_agent && agent_embed_t->is_contiguous() && agent_embed_t->size(0) == 4 &&
                    local_b.is_contiguous() && local_b.numel() == f_width &&
                    local_b.scalar_type() == torch::kFloat32 && radius > 0,
                "encode_tick: the local feature's W^T ", agent_embed_t->sizes(), ", b ",
                local_b.sizes(), ", radius ", radius);
  }
  if (per_agent) {
    if (!local) check_points_and_embedding(pos, *agent_embed_t, "agent_embed_t");
    check_f32(agent_out_t, "agent_out_t", 2);
    TORCH_CHECK(width == f_width && agent_crowd.numel() == (local ? 0 : f_width) &&
                    agent_crowd.scalar_type() == torch::kFloat32 &&
                    agent_crowd.is_contiguous() && agent_out_t.is_contiguous() &&
                    agent_out_t.size(0) == f_width && agent_out_t.size(1) == e,
                "encode_tick: per-agent r ", r_out.sizes(), ", crowd ", agent_crowd.sizes(),
                ", Wm^T ", agent_out_t.sizes());
  } else {
    TORCH_CHECK(width == e, "encode_tick: r ", r_out.sizes(), ", expected width ", e);
  }
  if (agent_frame) {
    check_f32(enc_o, "enc_o", 3);
    TORCH_CHECK(enc_o.is_contiguous() && enc_o.size(0) == cap && enc_o.size(1) == streams &&
                    enc_o.size(2) == 2,
                "enc_o: expected a contiguous [", cap, ", ", streams, ", 2]");
  }
  check_index(decode_rows, "decode_rows", n * streams);
  const float* pp = pos.data_ptr<float>();
  const float limit = static_cast<float>(bump_limit);
  const float inf = std::numeric_limits<float>::infinity();

  // ---- the hub: a new stream in slot j_new, then one step of all L
  float* hh_p = hub_h.data_ptr<float>();
  float* hc_p = hub_c.data_ptr<float>();
  float* op = origin.data_ptr<float>();
  std::fill(hh_p + j_new * hh, hh_p + (j_new + 1) * hh, 0.0f);
  std::fill(hc_p + j_new * hh, hc_p + (j_new + 1) * hh, 0.0f);
  double mx = 0.0, my = 0.0;  // a sequential float sum would drift at a crowd's size
  for (int64_t a = 0; a < n; ++a) {
    mx += pp[2 * a];
    my += pp[2 * a + 1];
  }
  op[2 * j_new] = n > 0 ? static_cast<float>(mx / static_cast<double>(n)) : 0.0f;
  op[2 * j_new + 1] = n > 0 ? static_cast<float>(my / static_cast<double>(n)) : 0.0f;
  const float* w1 = crowd_embed_t.data_ptr<float>();
  std::vector<float> crowd(e, -inf);
  for (int64_t a = 0; a < n; ++a) {
    const float x = pp[2 * a], y = pp[2 * a + 1];
    for (int64_t k = 0; k < e; ++k) crowd[k] = std::max(crowd[k], x * w1[k] + y * w1[e + k]);
  }
  if (n == 0) std::fill(crowd.begin(), crowd.end(), 0.0f);
  torch::Tensor hub_xh = at::empty({streams, e + hh}, pos.options());  // [L, pooled | h]
  float* hx = hub_xh.data_ptr<float>();
  for (int64_t l = 0; l < streams; ++l) {
    float* row = hx + l * (e + hh);
    const float ox = op[2 * l], oy = op[2 * l + 1];
    for (int64_t k = 0; k < e; ++k) {
      const float x = crowd[k] - (ox * w1[k] + oy * w1[e + k]);
      row[k] = use_bump ? bump(x, limit) : x;
    }
    std::memcpy(row + e, hh_p + l * hh, hh * sizeof(float));
  }
  torch::Tensor hub_gates = at::empty({streams, 4 * hh}, pos.options());
  gemm(hub_gates, hub_b, hub_xh, hub_w);
  lstm_activate(hub_gates, hub_c, hub_h);
  gemm(r_out, hub_out_b, hub_h, hub_out_t);  // r [L, W]

  // ---- the per-agent crowd: max_i W1' p_i, kept for tracks bridged later
  std::vector<float> feature;  // [N, F]: f_a ([2, N, F] local: rows of started streams, then
                               // the row starting now, which reads no displacement)
  if (local) {
    std::vector<float> vel(2 * n), still(2 * n, 0.0f);
    const float* lp0 = last_pos.data_ptr<float>();
    for (int64_t k = 0; k < 2 * n; ++k) vel[k] = pp[k] - lp0[k];
    feature.resize(2 * n * f_width);
    LocalScratch scratch;
    const float* wt = agent_embed_t->data_ptr<float>();
    const float* bp = local_b.data_ptr<float>();
    local_crowd(pp, vel.data(), n, wt, bp, f_width, static_cast<float>(radius),
                feature.data(), f_width, scratch);
    local_crowd(pp, still.data(), n, wt, bp, f_width, static_cast<float>(radius),
                feature.data() + n * f_width, f_width, scratch);
  } else if (per_agent) {
    const float* wa = agent_embed_t->data_ptr<float>();
    float* ac = agent_crowd.data_ptr<float>();
    std::fill(ac, ac + f_width, -inf);
    for (int64_t a = 0; a < n; ++a) {
      const float x = pp[2 * a], y = pp[2 * a + 1];
      for (int64_t k = 0; k < f_width; ++k)
        ac[k] = std::max(ac[k], x * wa[k] + y * wa[f_width + k]);
    }
    feature.resize(n * f_width);
    for (int64_t a = 0; a < n; ++a) {
      agent_feature_row(ac, pp[2 * a], pp[2 * a + 1], wa, f_width, gated, limit,
                        feature.data() + a * f_width);
    }
  }
  const int64_t rows = n * streams;
  torch::Tensor q = at::empty({rows, e}, pos.options());
  torch::Tensor dp = at::empty({rows, 2}, pos.options());
  torch::Tensor h = at::empty({rows, hd}, pos.options());
  torch::Tensor c = at::empty({rows, hd}, pos.options());
  torch::Tensor o = at::empty({rows, 2}, pos.options());
  if (n == 0) return {q, dp, h, c, o};

  // ---- the encoder rows' operand [q | dp | h] and their cells
  const int64_t* sl = slots.data_ptr<int64_t>();
  const bool* st = started.data_ptr<bool>();
  const float* lp = last_pos.data_ptr<float>();
  const float* w5 = host_embed_t.data_ptr<float>();
  const float* rp = r_out.data_ptr<float>();
  float* ehp = enc_h.data_ptr<float>();
  float* ecp = enc_c.data_ptr<float>();
  float* eop = agent_frame ? enc_o.data_ptr<float>() : nullptr;
  const int64_t in_width = e + 2 + hd;
  torch::Tensor xe = at::empty({rows, in_width}, pos.options());
  torch::Tensor fr = at::empty({per_agent ? rows : 0, f_width}, pos.options());  // f_a * r[l]
  float* xp = xe.data_ptr<float>();
  float* qp = q.data_ptr<float>();
  float* dpp = dp.data_ptr<float>();
  float* cp = c.data_ptr<float>();
  float* orow = o.data_ptr<float>();
  float* frp = fr.data_ptr<float>();
  const float* features = feature.data();  // the body captures by value: not the vector
  at::parallel_for(0, n, grain_rows(streams * in_width), [=](int64_t begin, int64_t end) {
    for (int64_t a = begin; a < end; ++a) {
      const float px = pp[2 * a], py = pp[2 * a + 1];
      const float dx = px - lp[2 * a], dy = py - lp[2 * a + 1];
      const int64_t slot = sl[a];
      for (int64_t l = 0; l < streams; ++l) {
        const int64_t r = a * streams + l;
        float* x = xp + r * in_width;
        float* qr = qp + r * e;
        const float* hs = ehp + (slot * streams + l) * hd;
        const float* cs = ecp + (slot * streams + l) * hd;
        if (l == j_new) {
          std::fill(x + e + 2, x + in_width, 0.0f);
          std::fill(cp + r * hd, cp + (r + 1) * hd, 0.0f);
        } else {
          std::memcpy(x + e + 2, hs, hd * sizeof(float));
          std::memcpy(cp + r * hd, cs, hd * sizeof(float));
        }
        float ox, oy;
        if (agent_frame) {
          float* eo = eop + (slot * streams + l) * 2;
          if (l == j_new) {
            eo[0] = px;
            eo[1] = py;
          }
          ox = eo[0];
          oy = eo[1];
        } else {
          ox = op[2 * l];
          oy = op[2 * l + 1];
        }
        orow[2 * r] = ox;
        orow[2 * r + 1] = oy;
        const float ux = px - ox, uy = py - oy;
        const float* rl = rp + l * width;
        if (per_agent) {  // q = W5 u here; + Wm (f * r) by the GEMM below
          for (int64_t k = 0; k < e; ++k) qr[k] = ux * w5[k] + uy * w5[e + k];
          const float* fa = features + ((local && !st[l]) ? n + a : a) * f_width;
          float* frr = frp + r * f_width;
          for (int64_t k = 0; k < f_width; ++k) frr[k] = fa[k] * rl[k];
        } else {
          for (int64_t k = 0; k < e; ++k) qr[k] = rl[k] * (ux * w5[k] + uy * w5[e + k]);
        }
        const float ddx = st[l] ? dx : 0.0f, ddy = st[l] ? dy : 0.0f;
        dpp[2 * r] = ddx;
        dpp[2 * r + 1] = ddy;
        x[e] = ddx;
        x[e + 1] = ddy;
      }
    }
  });
  if (per_agent) gemm(q, q, fr, agent_out_t);
  for (int64_t r = 0; r < rows; ++r) std::memcpy(xp + r * in_width, qp + r * e, e * sizeof(float));
  torch::Tensor enc_gates = at::empty({rows, 4 * hd}, pos.options());
  gemm(enc_gates, enc_b, xe, enc_w);
  lstm_activate(enc_gates, c, h);
  const float* hp = h.data_ptr<float>();
  for (int64_t a = 0; a < n; ++a) {  // the new state back into the track's slot
    const int64_t at_slot = sl[a] * streams * hd;
    std::memcpy(ehp + at_slot, hp + a * streams * hd, streams * hd * sizeof(float));
    std::memcpy(ecp + at_slot, cp + a * streams * hd, streams * hd * sizeof(float));
  }
  return {gather_rows(q, decode_rows), gather_rows(dp, decode_rows), gather_rows(h, decode_rows),
          gather_rows(c, decode_rows), gather_rows(o, decode_rows)};
}

// engine/noise.py's "gaussian" noise (standard_normal: splitmix64 keyed by (seed, track, tick),
// Box-Muller) natively, the same arithmetic in the same order: uniforms bit for bit, normals
// within a float32 rounding of numpy's (its log and cos are its own SIMD ones). Why: numpy's
// ~40 passes over the draws took 0.12 ms at one track and 8 ms at 500 (a tenth of the floor).
inline uint64_t splitmix64(uint64_t x) {
  uint64_t z = x + 0x9E3779B97F4A7C15ull;
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
  return z ^ (z >> 31);
}

inline double keyed_uniform(uint64_t base, uint64_t counter) {  // in (0, 1)
  const uint64_t bits = splitmix64(base + counter * 0x9E3779B97F4A7C15ull);
  return (static_cast<double>(bits >> 11) + 0.5) * (1.0 / 9007199254740992.0);  // 2^-53
}

// keys [A] (the uint64 track keys' bits as int64), ticks [A] -> [samples, A, dim] float32 N(0, 1)
torch::Tensor keyed_normal(uint64_t seed, const torch::Tensor& keys, const torch::Tensor& ticks,
                           int64_t samples, int64_t dim) {
  for (const torch::Tensor* t : {&keys, &ticks})
    TORCH_CHECK(t->scalar_type() == torch::kInt64 && t->dim() == 1 && t->is_contiguous(),
                "keys / ticks: expected contiguous int64 vectors, got ", t->sizes());
  TORCH_CHECK(keys.size(0) == ticks.size(0) && samples >= 0 && dim >= 0,
              "keyed_normal: keys ", keys.sizes(), ", ticks ", ticks.sizes(), ", samples ",
              samples, ", dim ", dim);
  const int64_t agents = keys.size(0), n = samples * dim;
  torch::Tensor out = at::empty({samples, agents, dim}, keys.options().dtype(at::kFloat));
  const int64_t* kp = keys.data_ptr<int64_t>();
  const int64_t* tp = ticks.data_ptr<int64_t>();
  float* op = out.data_ptr<float>();
  const double two_pi = 2.0 * M_PI;
  // a task of ~1024 draws (~40 us: a log and a cos in double each): ten people's 20 x 8
  // draws split over two threads (4096, before, kept them on one)
  at::parallel_for(0, agents, std::max<int64_t>(1, 1024 / std::max<int64_t>(n, 1)),
                   [=](int64_t begin, int64_t end) {
    for (int64_t a = begin; a < end; ++a) {
      const uint64_t base = splitmix64(splitmix64(static_cast<uint64_t>(kp[a]) ^ seed) ^
                                       static_cast<uint64_t>(tp[a]));
      for (int64_t c = 0; c < n; ++c) {  // draw c is sample c / dim's coordinate c % dim
        const double u1 = keyed_uniform(base, static_cast<uint64_t>(c));
        const double u2 = keyed_uniform(base, static_cast<uint64_t>(n + c));
        const double normal = std::sqrt(-2.0 * std::log(u1)) * std::cos(two_pi * u2);
        op[((c / dim) * agents + a) * dim + c % dim] = static_cast<float>(normal);
      }
    }
  });
  return out;
}

// samples [K, T, N, 2], float32 on the CPU, each (x, y) pair contiguous: what `track_major`
// and `summarize` read
void check_samples(const torch::Tensor& samples, const char* name) {
  TORCH_CHECK(samples.scalar_type() == torch::kFloat32 && samples.device().is_cpu() &&
                  samples.dim() == 4 && samples.size(3) == 2 && samples.stride(3) == 1,
              name, ": samples ", samples.sizes(), ", expected float32 [K, T, N, 2] with "
              "(x, y) pairs contiguous");
}

// samples [K, T, N, 2] (any strides but the last: the engine's is a view of its [T, K, N, 2]
// rollout) -> [N, K, T, 2] contiguous: each track's samples together, the full and compact
// tiers' layout (wire/messages.py _track_major). Why in the tick: its samples were just written
// and are in cache; the same transpose in the encode after it, on a cold CPU at 2.5 Hz, took
// 111 us at 100 tracks (16 hot).
torch::Tensor track_major(const torch::Tensor& samples) {
  check_samples(samples, "track_major");
  const int64_t k_len = samples.size(0), steps = samples.size(1), tracks = samples.size(2);
  const int64_t sk = samples.stride(0), st = samples.stride(1), sn = samples.stride(2);
  torch::Tensor out = at::empty({tracks, k_len, steps, 2}, samples.options());
  const float* src = samples.data_ptr<float>();
  float* dst = out.data_ptr<float>();
  for (int64_t k = 0; k < k_len; ++k)
    for (int64_t t = 0; t < steps; ++t) {
      const float* row = src + k * sk + t * st;
      float* col = dst + (k * steps + t) * 2;
      for (int64_t n = 0; n < tracks; ++n)
        std::memcpy(col + n * k_len * steps * 2, row + n * sn, 2 * sizeof(float));
    }
  return out;
}

// Each agent's weight of each learned hypothesis (StarNet.hypothesis_weights): softmax over K of
// relu(h W1 + b1) W2 + b2; h [A, Hd] (any row stride), w1_t [Hd, H1], b1 [H1], w2_t [H1, K],
// b2 [K], all float32, the weights contiguous -> [A, K]. Why native: the module's four ATen
// ops and their Python cost 50 us a tick at ten people, this call a few.
torch::Tensor hypothesis_weights(const torch::Tensor& h, const torch::Tensor& w1_t,
                                 const torch::Tensor& b1, const torch::Tensor& w2_t,
                                 const torch::Tensor& b2) {
  check_f32(h, "h", 2);
  for (const torch::Tensor* t : {&w1_t, &w2_t}) check_f32(*t, "w1_t / w2_t", 2);
  const int64_t agents = h.size(0), hd = h.size(1), width = w1_t.size(1), k_len = w2_t.size(1);
  TORCH_CHECK(w1_t.is_contiguous() && w2_t.is_contiguous() && b1.is_contiguous() &&
                  b2.is_contiguous() && h.stride(1) == 1 && w1_t.size(0) == hd &&
                  w2_t.size(0) == width && b1.numel() == width && b2.numel() == k_len &&
                  k_len > 0 && b1.scalar_type() == torch::kFloat32 &&
                  b2.scalar_type() == torch::kFloat32 && b1.device().is_cpu() &&
                  b2.device().is_cpu(),
              "hypothesis_weights: h ", h.sizes(), ", w1_t ", w1_t.sizes(), ", b1 ", b1.sizes(),
              ", w2_t ", w2_t.sizes(), ", b2 ", b2.sizes());
  torch::Tensor out = at::empty({agents, k_len}, h.options());
  const float *hp = h.data_ptr<float>(), *w1 = w1_t.data_ptr<float>(), *w2 = w2_t.data_ptr<float>();
  const float *c1 = b1.data_ptr<float>(), *c2 = b2.data_ptr<float>();
  float* op = out.data_ptr<float>();
  const int64_t hs = h.stride(0);
  std::vector<float> hidden(width);
  for (int64_t a = 0; a < agents; ++a) {
    const float* __restrict x = hp + a * hs;
    float* __restrict y = hidden.data();
    float* __restrict logits = op + a * k_len;
    std::memcpy(y, c1, width * sizeof(float));
    for (int64_t i = 0; i < hd; ++i)
      for (int64_t j = 0; j < width; ++j) y[j] += x[i] * w1[i * width + j];
    for (int64_t j = 0; j < width; ++j) y[j] = y[j] > 0.0f ? y[j] : 0.0f;
    std::memcpy(logits, c2, k_len * sizeof(float));
    for (int64_t i = 0; i < width; ++i)
      for (int64_t k = 0; k < k_len; ++k) logits[k] += y[i] * w2[i * k_len + k];
    float top = logits[0];
    for (int64_t k = 1; k < k_len; ++k) top = logits[k] > top ? logits[k] : top;
    double sum = 0.0;
    for (int64_t k = 0; k < k_len; ++k) {
      logits[k] = std::exp(logits[k] - top);
      sum += logits[k];
    }
    const float scale = static_cast<float>(1.0 / sum);
    for (int64_t k = 0; k < k_len; ++k) logits[k] *= scale;
  }
  return out;
}

// The samples' summary per track and step, the quantities wire/messages.py summarize computes:
// the (weighted) mean and the covariance about it, normalised by the weights' sum (by K without
// weights). samples [K, T, N, 2] (any strides but the last: the engine's is a view of its
// [T, K, N, 2] rollout), weights [N, K] or none -> mean [N, T, 2], cov [N, T, 3] (xx, xy, yy),
// float32, summed in float64. Why native: numpy's is some fifteen small ops, which a tick at
// 2.5 Hz runs on a cold CPU (measured, 10 tracks: 252 us after 0.4 s idle, 24 hot).
std::tuple<torch::Tensor, torch::Tensor> summarize(const torch::Tensor& samples,
                                                   const c10::optional<torch::Tensor>& weights) {
  check_samples(samples, "summarize");
  const int64_t k_len = samples.size(0), steps = samples.size(1), tracks = samples.size(2);
  const int64_t sk = samples.stride(0), st = samples.stride(1), sn = samples.stride(2);
  // [K, N]: one sample's weight of every track in a row, as the loops over tracks read them
  std::vector<double> w(k_len * tracks, 1.0 / std::max<int64_t>(k_len, 1));
  if (weights) {
    TORCH_CHECK(weights->scalar_type() == torch::kFloat32 && weights->device().is_cpu() &&
                    weights->dim() == 2 && weights->size(0) == tracks &&
                    weights->size(1) == k_len,
                "summarize: weights ", weights->sizes(), ", expected float32 [", tracks, ", ",
                k_len, "]");
    const torch::Tensor wc = weights->contiguous();
    const float* wp = wc.data_ptr<float>();
    for (int64_t n = 0; n < tracks; ++n) {
      double sum = 0.0;
      for (int64_t k = 0; k < k_len; ++k) sum += wp[n * k_len + k];
      for (int64_t k = 0; k < k_len; ++k) w[k * tracks + n] = wp[n * k_len + k] / sum;
    }
  }
  const float* x = samples.data_ptr<float>();
  const int64_t cells = steps * tracks;  // [T, N]
  std::vector<double> mean(2 * cells, 0.0), cov(3 * cells, 0.0);
  for (int64_t k = 0; k < k_len; ++k)
    for (int64_t t = 0; t < steps; ++t) {
      const float* xt = x + k * sk + t * st;
      const double* wk = w.data() + k * tracks;
      double* mt = mean.data() + 2 * t * tracks;
      for (int64_t n = 0; n < tracks; ++n) {
        mt[2 * n] += wk[n] * xt[n * sn];
        mt[2 * n + 1] += wk[n] * xt[n * sn + 1];
      }
    }
  for (int64_t k = 0; k < k_len; ++k)  // about the mean: no digits lost to far positions
    for (int64_t t = 0; t < steps; ++t) {
      const float* xt = x + k * sk + t * st;
      const double* wk = w.data() + k * tracks;
      const double* mt = mean.data() + 2 * t * tracks;
      double* ct = cov.data() + 3 * t * tracks;
      for (int64_t n = 0; n < tracks; ++n) {
        const double dx = xt[n * sn] - mt[2 * n], dy = xt[n * sn + 1] - mt[2 * n + 1];
        ct[3 * n] += wk[n] * dx * dx;
        ct[3 * n + 1] += wk[n] * dx * dy;
        ct[3 * n + 2] += wk[n] * dy * dy;
      }
    }
  const auto opts = samples.options();
  torch::Tensor mean_out = at::empty({tracks, steps, 2}, opts);
  torch::Tensor cov_out = at::empty({tracks, steps, 3}, opts);
  float* mo = mean_out.data_ptr<float>();
  float* co = cov_out.data_ptr<float>();
  for (int64_t t = 0; t < steps; ++t)
    for (int64_t n = 0; n < tracks; ++n) {
      const int64_t c = t * tracks + n, o = n * steps + t;  // [T, N] -> [N, T]
      for (int d = 0; d < 2; ++d) mo[2 * o + d] = static_cast<float>(mean[2 * c + d]);
      for (int d = 0; d < 3; ++d) co[3 * o + d] = static_cast<float>(cov[3 * c + d]);
    }
  return {mean_out, cov_out};
}

// Empty parallel regions on the calling thread's OpenMP team for `us` microseconds. Between
// regions the team's threads spin rather than sleep, so that their cores are awake when the
// next tick forks (serve/daemon.py's keep-warm: on a VM, waking a core that has slept for a
// frame's interval took 7-11 ms). -> the µs it took, measured here, without the GIL: well past
// `us`, a region waited for a thread kept from its core (the caller's own clock would also
// count its wait for the GIL, up to Python's 5 ms switch interval).
int64_t keep_awake(int64_t us) {
  const auto start = std::chrono::steady_clock::now();
  const auto end = start + std::chrono::microseconds(us);
  const int threads = omp_get_max_threads();
  std::atomic<int64_t> joined{0};  // each thread's arrival: the region is not elided
  do {
#pragma omp parallel num_threads(threads)
    joined.fetch_add(1, std::memory_order_relaxed);
  } while (std::chrono::steady_clock::now() < end);
  const auto took = std::chrono::steady_clock::now() - start;
  return std::chrono::duration_cast<std::chrono::microseconds>(took).count();
}

// The calling thread's OpenMP helpers (its team's threads but its own; libgomp keeps a pool
// per calling thread) that helpers_sched_idle(true) put at SCHED_IDLE, by thread id.
thread_local std::vector<pid_t> idle_helpers;

// Whether thread id `tid` is still a thread of this process: a pool's thread may have ended
// since, and its id be another process's.
bool is_ours(pid_t tid) { return syscall(SYS_tgkill, getpid(), tid, 0) == 0; }

// After a parallel region libgomp's helpers spin on for a while (GOMP_SPINCOUNT) before they
// sleep: a core that Zenoh's threads then wait for. At SCHED_IDLE, any other thread takes that
// core at once (the scheduler counts it as idle), also while keep_awake's regions spin on it.
// Both ways the caller sets the policies by id: true after a region in which the helpers only
// say who they are (they run at the normal policy then: no region waits on a helper at
// SCHED_IDLE), false with no region at all (a helper starved at SCHED_IDLE on a loaded host
// need not run first). -> how many helpers could not be changed (one that has ended is not
// counted; one that refused the way back stays listed, for the next call). Leaving SCHED_IDLE
// needs RLIMIT_NICE >= 20 (at nice 0) or CAP_SYS_NICE.
int64_t helpers_sched_idle(bool idle) {
  const sched_param param{};
  int64_t failed = 0;
  if (!idle) {  // those that refuse stay listed: they are still at SCHED_IDLE
    std::vector<pid_t> refused;
    for (const pid_t tid : idle_helpers)
      if (is_ours(tid) && sched_setscheduler(tid, SCHED_OTHER, &param) != 0 && errno != ESRCH)
        refused.push_back(tid);
    idle_helpers.swap(refused);
    return static_cast<int64_t>(idle_helpers.size());
  }
  const int threads = omp_get_max_threads();
  std::vector<pid_t> ids(threads, 0);
  int team = 1;  // libgomp may give fewer threads than asked (OMP_DYNAMIC, a thread limit)
#pragma omp parallel num_threads(threads)
  {
    ids[omp_get_thread_num()] = static_cast<pid_t>(syscall(SYS_gettid));
#pragma omp master
    team = omp_get_num_threads();
  }
  for (int t = 1; t < team; ++t) {
    if (sched_setscheduler(ids[t], SCHED_IDLE, &param) != 0)
      ++failed;
    else if (std::find(idle_helpers.begin(), idle_helpers.end(), ids[t]) == idle_helpers.end())
      idle_helpers.push_back(ids[t]);
  }
  return failed;
}

}  // namespace

// Every entry point releases the GIL: ATen needs none, and the daemon's other workers, Zenoh's
// callbacks and status queries run Python beside a rollout (torch's own ops release it too).
PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  using release_gil = py::call_guard<py::gil_scoped_release>;
  m.def("keep_awake", &keep_awake, release_gil(),
        "empty parallel regions for us microseconds (the team's cores stay awake); -> µs taken");
  m.def("helpers_sched_idle", &helpers_sched_idle, release_gil(),
        "the calling thread's OpenMP helpers to SCHED_IDLE (true) or back (false); -> failures");
  m.def("openmp_threads", &omp_get_max_threads,
        "the OpenMP runtime's thread count, as the kernels see it (torch's, if it is torch's)");
  m.def("gemm", &gemm, release_gil(), "out = base + a b (float32, small shapes)");
  m.def("gemm_with_tile", &gemm_with_tile, release_gil(),
        "gemm with the register tile of \"avx512\" or \"avx2\" builds (tests)");
  m.def("gemm_tile", &gemm_tile_name, "this build's register tile: \"avx512\" or \"avx2\"");
  m.def("bfloat16_gemm", &bfloat16_gemm_name,
        "whose bfloat16 step GEMM a native rollout runs: MKL's with a float32 product, or ATen's");
  m.def("bfloat16_mm", &bfloat16_mm, release_gil(),
        "out = a b, float32 from bfloat16: the GEMM of a bfloat16 rollout step");
  m.def("use_bfloat16_gemm", &use_bfloat16_gemm,
        "'mkl' (the default, where this torch has it) or 'aten': the bfloat16 step GEMM");
  m.def("lstm_activate", &lstm_activate, release_gil(),
        "an LSTM cell's nonlinearities and update, in place");
  m.def("use_activation", &use_activation,
        "'avx2' (this build's default where it has AVX2 and FMA, but AVX-512) or 'generic': the "
        "loops of the cells' float32 activation, for the process");
  m.def("activation", &activation_name, "the cells' activation loops now: 'avx2' or 'generic'");
  m.def("agent_feature", &agent_feature, release_gil(),
        "the per-agent interaction's operand columns");
  py::class_<RolloutWeights>(m, "RolloutWeights", "what a native rollout reads of the model")
      .def(py::init([](torch::Tensor first_w, torch::Tensor first_shift, torch::Tensor constant_w,
                       torch::Tensor step_bias, torch::Tensor step_w,
                       c10::optional<torch::Tensor> step_low,
                       c10::optional<torch::Tensor> row_gates, int64_t row_width,
                       torch::Tensor head_w, torch::Tensor head_b, bool heading,
                       double min_speed, c10::optional<torch::Tensor> hub_w, torch::Tensor hub_b,
                       torch::Tensor crowd_embed_t, torch::Tensor pool_t, torch::Tensor msg_w,
                       torch::Tensor msg_b, torch::Tensor agent_embed_t, bool bump,
                       bool per_agent, bool gated, double bump_limit, bool local,
                       torch::Tensor local_b, double radius) {
             return RolloutWeights{first_w,   first_shift, constant_w,   step_bias,   step_w,
                                   step_low,  row_gates,   row_width,    head_w,      head_b,
                                   heading,   min_speed,   hub_w,        hub_b,       crowd_embed_t,
                                   pool_t,    msg_w,       msg_b,        agent_embed_t, bump,
                                   per_agent, gated,       bump_limit,   local,       local_b,
                                   radius};
           }),
           py::arg("first_w"), py::arg("first_shift"), py::arg("constant_w"),
           py::arg("step_bias"), py::arg("step_w"), py::arg("step_low"), py::arg("row_gates"),
           py::arg("row_width"), py::arg("head_w"), py::arg("head_b"), py::arg("heading"),
           py::arg("min_speed"), py::arg("hub_w"), py::arg("hub_b"), py::arg("crowd_embed_t"),
           py::arg("pool_t"), py::arg("msg_w"), py::arg("msg_b"), py::arg("agent_embed_t"),
           py::arg("bump"), py::arg("per_agent"), py::arg("gated"), py::arg("bump_limit"),
           py::arg("local"), py::arg("local_b"), py::arg("radius"));
  m.def("rollout", &rollout, release_gil(),
        "a rollout chunk: its first step's set-up, then every step, in one call");
  m.def("track_major", &track_major, release_gil(),
        "samples [K, T, N, 2] -> [N, K, T, 2] contiguous (the full and compact tiers' layout)");
  m.def("hypothesis_weights", &hypothesis_weights, release_gil(),
        "softmax(relu(h W1 + b1) W2 + b2) per agent: the learned hypotheses' weights [A, K]");
  m.def("summarize", &summarize, release_gil(),
        "samples [K, T, N, 2], weights [N, K] or None -> mean [N, T, 2], cov [N, T, 3]",
        py::arg("samples"), py::arg("weights") = py::none());
  m.def("keyed_normal", &keyed_normal, release_gil(),
        "engine/noise.py's keyed Gaussian noise [samples, A, dim]");
  m.def("encode_tick", &encode_tick, release_gil(),
        "one tick of the streaming engine's hub and encoder for one scene");
}
