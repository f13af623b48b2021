"""lpr_core: LiDAR place recognition without ROS: preprocessing, descriptor models, keyframe database,
loop-closure detector, training, evaluation and the LiDAR simulator. Imports without rclpy.

OpenMP threads (torch, BLAS) sleep while they wait instead of spinning, unless the user chose otherwise: on a robot
the model shares its cores with the SLAM it serves, and spinning threads measured 10x slower network passes on a
loaded 2-core machine. It must be set before torch is imported, hence here.
"""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
