"""lpr_core: LiDAR place recognition without ROS: preprocessing, descriptor models, keyframe database,
loop-closure detector, evaluation and the LiDAR simulator. Imports without rclpy."""
