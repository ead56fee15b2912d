"""Data I/O: PointCloud2 codec, ROS 2 bags, point-cloud files, dataset formats and the synthetic world."""
