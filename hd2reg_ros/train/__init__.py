"""Training data: pair datasets (synthetic, KITTI layout, 3DMatch layout), augmentation and batch collation."""
