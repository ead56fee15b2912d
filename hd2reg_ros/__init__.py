"""hd2reg_ros: HD2Reg LiDAR registration with a ROS 2 (Jazzy) node.

Layers, imports pointing down only (``test/test_layers.py`` walks every import, lazy ones included):
``cli`` -> ``ros/`` -> ``train/`` -> ``eval/`` -> ``odometry`` -> ``registration/`` -> ``model/`` -> ``data/`` ->
``geometry/`` and ``config``. The odometry never imports the network (``model/``); ``train`` and ``ros`` do not
import each other. ``cli`` is on top because its ``replay`` command drives the ROS replay client. Nothing outside
``ros/`` imports rclpy (``cli`` only inside the functions that start ROS).
"""

__version__ = "0.1.0"
