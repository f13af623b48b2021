"""lpr_ros: the rclpy loop-closure node and rosbags replay, both driving the one lpr_core detector."""
