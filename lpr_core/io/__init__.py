"""File readers and point layouts (KITTI .bin, PCD, NCLT .bin, KITTI calibration and poses, npz sequences):
used by the datasets and by msg_adapters, importing neither ROS nor the message adapters."""
