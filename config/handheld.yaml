# Hand-held (or head- or backpack-mounted) capture: the motion model's plausibility bounds of a person, not a car.
# The defaults (config/register_node.yaml) bound a vehicle: 90 deg/s, 10 deg/s^2, 4 m/s^2. A person looking
# around turns the sensor at 100-200 deg/s and accelerates the turn by hundreds of deg/s^2, so under the vehicle
# bounds most frames of a walk are "large corrections" that wait for the registrar's cross-check. And a turned
# hand makes consecutive scans sample the surfaces at different places, which biases the local map's
# point-to-point ICP (a few cm per frame on Livox-style scans): VGICP refines it (odometry.track_refine). A hand's
# turn also changes its rate by tens of deg/s from one sweep to the next, faster than the motion model's velocity
# follows: sweeps with per-point times are deskewed again with their own twist, measured from their two halves on
# the local map (odometry.deskew_refine; docs/HANDHELD_DISTORTED.md). A forward-looking Livox close to a wall
# returns more points than the network's budget (hd2reg.network_points), and such a sparse-field cloud loses
# matches at the coarser voxel (docs/SENSORS.md): the network keeps the model's voxel here.
# Measured: scripts/bench_handheld.py, docs/HANDHELD.md and docs/HANDHELD_DISTORTED.md. Only these keys change; the rest are the defaults.
#   hd2reg odometry BAG --out OUT --config config/handheld.yaml [--checkpoint livox]
#   ros2 run hd2reg_ros register_node --ros-args --params-file config/handheld.yaml
register_node:
  ros__parameters:
    odometry:
      max_angular_rate_dps: 300.0
      max_angular_accel_dps2: 500.0
      max_accel_mps2: 8.0
      max_speed_mps: 5.0
      track_refine: vgicp
      deskew_refine: split
    hd2reg:
      network_points: 0
