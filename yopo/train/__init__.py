"""Training, one idea per module:

* ``matcher.py``, ``losses.py``: the Hungarian matcher and ``SetCriterion``;
* ``settings.py``: the knobs of a stage (``params['train']``, ``finetune.*``) and the accumulation;
* ``optim.py``: the parameter groups, AdamW and the EMA; ``schedule.py``: the lr and pose-loss schedules;
* ``step.py``: YOPO's forward-and-loss step; ``held_out.py``: the evaluation run during training;
* ``engine.py``: the loop (``Trainer``: accumulation, AMP, DDP, checkpoints, budget, guard rails);
* ``checkpoint.py``: atomic, resumable checkpoints; ``distributed.py``: DDP helpers and the
  resumable sampler; ``logging.py``: progress lines, metric tables and DVC plots;
* ``stage.py``: one stage from params, the body of ``python -m yopo train``
  (:func:`yopo.train.stage.run_training`).

Where the paper's training facts live:

* AdamW lr 1e-4, backbone 1e-5, weight decay 1e-4, clip 0.1, 12 epochs, lr x0.1 after epoch 11,
  global batch 16: ``params.yaml: train.*`` (accumulation = global / (per-GPU batch x GPUs)).
* RFT (YOPO*: 12 more epochs on REAL275 from the joint model): ``finetune.*`` with ``--finetune``.
* HouseCat6D lr 2e-4: the ``housecat6d`` variant (``train.lr: 2.0e-4``; the backbone keeps 1e-5,
  as the paper only names the learning rate).
"""

__all__ = ["matcher", "losses", "settings", "optim", "schedule", "step", "held_out", "engine", "checkpoint",
           "distributed", "logging", "stage"]
