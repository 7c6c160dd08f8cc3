"""ROS 2 on Zenoh without ROS: the messages a cell speaks, as CDR by ``rosbags``
(``msgs``), and the wire of ROS 2's own Zenoh middleware, rmw_zenoh (``rmw_zenoh``: key
expressions, attachments, liveliness tokens). Below the cell, the evaluation and the actor,
which record in these types (``services/records``)."""
