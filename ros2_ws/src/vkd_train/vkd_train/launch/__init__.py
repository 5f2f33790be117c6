"""Commands that run vkd's ROS 2 nodes as processes: ``vkd record`` and evaluation over ROS."""
