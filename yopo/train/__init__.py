"""Training: matcher and losses (``matcher.py``, ``losses.py``), the loop (``engine.py``),
resumable checkpoints (``checkpoint.py``), DDP helpers (``distributed.py``) and metrics logging
(``logging.py``). Entry point: ``python -m yopo train`` (:func:`yopo.train.engine.run_training`).

Where the paper's training facts live:

* AdamW lr 1e-4, backbone 1e-5, weight decay 1e-4, clip 0.1, 12 epochs, lr x0.1 after epoch 11,
  global batch 16: ``params.yaml: train.*`` (accumulation = global / (per-GPU batch x GPUs)).
* RFT (YOPO*: 12 more epochs on REAL275 from the joint model): ``finetune.*`` with ``--finetune``.
* HouseCat6D lr 2e-4: the ``housecat6d`` variant (``train.lr: 2.0e-4``; the backbone keeps 1e-5,
  as the paper only names the learning rate).
"""

__all__ = ["engine", "checkpoint", "distributed", "logging"]
