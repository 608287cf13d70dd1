"""``hydra/launcher=ensemble``: a sweep's compatible LAA jobs trained as one batched run."""
