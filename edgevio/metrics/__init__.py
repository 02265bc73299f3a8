"""Trajectory and attitude metrics with evo's definitions (REFERENCE.md section 6).

associate -> align -> ape / rpe; kitti for KITTI odometry t_rel/r_rel; attitude for seed 003's
roll/pitch errors; dead_reckoning for the IMU-only baseline. Quaternions are xyzw throughout.
"""
