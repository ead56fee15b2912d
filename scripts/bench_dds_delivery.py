#!/usr/bin/env python3
"""How many clouds of a bag played at its rate reach an idle best-effort subscriber (no node, nothing else
running): the DDS transport's share of a live node's unanswered frames.

    .venv/bin/python scripts/bench_dds_delivery.py demo_out/bag
    FASTRTPS_DEFAULT_PROFILES_FILE=config/fastdds_large_clouds.xml .venv/bin/python scripts/bench_dds_delivery.py demo_out/bag

Plays BAG with ``hd2reg replay --rate 1`` in a subprocess (same environment: the Fast DDS profile, if set,
applies to both sides) on a random ROS_DOMAIN_ID with localhost discovery, counts what a best-effort depth-5
subscription on the cloud topic receives, and prints ``received N of M``.
"""

from __future__ import annotations

import argparse
import os
import random
import subprocess
import sys
import time


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bag")
    p.add_argument("--topic", default="/points")
    args = p.parse_args()
    os.environ.update(ROS_DOMAIN_ID=str(random.randint(1, 200)), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    os.environ.setdefault("ROS_LOG_DIR", "/tmp/hd2reg_ros_log")

    import rclpy
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    from hd2reg_ros.data.bag import count_messages

    sent = count_messages(args.bag, args.topic)
    rclpy.init()
    node = rclpy.create_node("dds_delivery_counter")
    got = []
    qos = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST)
    node.create_subscription(PointCloud2, args.topic, lambda m: got.append(m.header.stamp), qos)
    replay = subprocess.Popen([sys.executable, "-m", "hd2reg_ros.cli", "replay", args.bag, "--out",
                               "/tmp/hd2reg_dds_delivery", "--rate", "1", "--frame-timeout", "0.2", "--quiet"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    while replay.poll() is None:
        rclpy.spin_once(node, timeout_sec=0.05)
    end = time.monotonic() + 2.0
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    print(f"received {len(got)} of {sent} clouds "
          f"(FASTRTPS_DEFAULT_PROFILES_FILE={os.environ.get('FASTRTPS_DEFAULT_PROFILES_FILE', '<unset>')})")
    node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    main()
