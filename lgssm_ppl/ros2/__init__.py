"""ROS 2 recordings in and out: bags stored as MCAP with CDR-encoded messages.

- :mod:`lgssm_ppl.ros2.bag`: opens a bag (a directory with ``metadata.yaml`` or one ``.mcap``
  file) through ``rosbags``, lists its topics and reads one topic's messages.
- :mod:`lgssm_ppl.ros2.messages`: what the importer takes from a message: a frame from
  ``sensor_msgs/msg/Image`` or ``CompressedImage``, an action from a command, a state from
  ``sensor_msgs/msg/JointState``.
- :mod:`lgssm_ppl.ros2.importer`: ``lgssm import``: resampling to the control period,
  splitting at gaps, episode logs with their provenance.
- :mod:`lgssm_ppl.ros2.exporter`: ``lgssm export-ros2``: episode logs as a bag.

``rosbags`` and ``mcap-ros2-support`` are the optional extra ``ros2``
(``pip install 'lgssm-ppl[ros2]'``); docs/design/ros2-import.md says why the importer reads
through ``rosbags``.
"""
