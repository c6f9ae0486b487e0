"""Offline work on ETH/UCY: data, batches, training, evaluation, baselines, the report."""
