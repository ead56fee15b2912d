"""Training: pair datasets (``synthetic_pairs``, ``kitti_pairs``, ``threedmatch_pairs``, ``precomputed_pairs``,
on ``pair_sample`` / ``pair_dataset`` / ``pair_sampling`` / ``cache``), augmentation, batch collation, validation
and the trainer (``trainer``; data-parallel under torchrun through ``distributed``)."""
