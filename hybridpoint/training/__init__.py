"""Training: one loop, pluggable objectives.

- ``loop``: the loop every run goes through (DDP under torchrun, the non-finite guard,
  exact resume, checkpoints, metrics rows, SIGTERM / SIGINT) and ``Objective``, what an
  objective provides.
- ``cells``: the paper's cell objective (detector cross-entropy over 8x8 cells, plus the
  descriptor loss in the joint stage): ``hybrid-train train``.
- ``finetune``: the hybrid fine-tuning objective of the shipped model (a pretrained
  ALIKED, dense score maps, sparse descriptors): ``hybrid-train finetune``.
- ``schedule``: the learning-rate schedule (warm-up, then constant or cosine).
- ``augment``: the photometric augmentations (nothing geometric).
- ``checkpoint``: reading and writing training checkpoints, the RNG states.
- ``adaptation``: Homographic Adaptation, the pseudo-labels the cell objective trains on
  (``hybrid-train label``); ``labels``: their files, one per shard.

The losses are ``hybridpoint.losses``.
The command line (``hybridpoint.cli.train``) imports this package, never the other way round.
"""
