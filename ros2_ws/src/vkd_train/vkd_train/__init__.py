"""vkd_train: everything between a pixel environment and a deployed head, by role.

* :mod:`vkd_train.bags` -- KD bags: their schema, writer, repair, provenance, the dataset reader
  and the ``vkd bag`` commands. No ROS at import time.
* :mod:`vkd_train.learn` -- teachers, distillation, evaluation, agreement, sweeps and reports.
  No ROS at import time.
* :mod:`vkd_train.bench` -- one module per ``vkd bench`` target. No ROS at import time.
* :mod:`vkd_train.launch` -- commands that start vkd's ROS 2 nodes as processes (``vkd record``,
  evaluation over ROS); they import ``rclpy`` only inside the functions that talk to ROS.
* :mod:`vkd_train.nodes` -- the ``recorder`` and ``player`` nodes (``ros2 run vkd_train ...``).
* :mod:`vkd_train.cli` -- the ``vkd`` command and ``vkd demo``.

``docs/architecture.md`` says what each may import. ``vkd_train.dataset`` (the public dataset
API) still works; it is :mod:`vkd_train.bags.dataset`.
"""
