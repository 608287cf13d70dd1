"""What a run keeps on disk, below the training loop that writes it.

* :mod:`laa_rl.storage.checkpoint`: the checkpoint file (its payload, atomic saves, resume);
* :mod:`laa_rl.storage.rundir`: the run directory (its lock, the model-defining settings,
  the ``.hydra/`` record, strict JSON, ``previous/`` and every evaluation kept).

Both import nothing of laa-rl but each other, so the loop (:mod:`laa_rl.train`), the
evaluation and the online models can use them.
"""
