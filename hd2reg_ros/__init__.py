"""hd2reg_ros: HD2Reg LiDAR registration with a ROS 2 (Jazzy) node.

Layers (imports point down only): ``ros/`` -> ``cli`` -> ``odometry`` -> ``registration/`` -> ``model/`` ->
``data/``, ``eval/`` -> ``geometry/``. Nothing below ``ros/`` imports rclpy.
"""

__version__ = "0.1.0"
