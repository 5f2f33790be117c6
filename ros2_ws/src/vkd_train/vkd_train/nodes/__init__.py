"""ROS 2 nodes of vkd_train: ``recorder`` (teacher rollouts into a KD bag) and ``player`` (replay)."""
