"""What a run saw and did, in the formats robotics people read: MCAP recordings with ROS 2
schemas (``mcap``: Foxglove, ``ros2 bag``, rosbags) and a live view in Rerun (``live_view``)."""
