"""A cell the trained controller can drive: a real camera and arm, or the simulated cell dressed as
a ROS 2 robot, over ROS 2's own Zenoh middleware (rmw_zenoh's key expressions, attachments and
liveliness tokens), a plain camera through OpenCV, or an arm driver of one class.

    acch-servo sim-robot -l tcp/127.0.0.1:7447          # the MuJoCo cell as a ROS 2 robot
    acch-servo servo --checkpoint runs/train/checkpoint.msgpack --record-goal goal/   # once, at the grasp pose
    acch-servo servo --checkpoint runs/train/checkpoint.msgpack --goal goal/ --record run.mcap

Modules: ``ros_types`` (the messages, CDR by ``rosbags``), ``rmw_zenoh`` (the wire), ``arm``
(the arm's model, its limits and the driver interface), ``safety`` (limits, the watchdog, the
stop), ``sources`` (where images and joints come from and commands go), ``controller`` (one
closed-loop step from an image), ``recording`` (MCAP), ``live_view`` (Rerun), and the commands
``servo``, ``sim_robot`` and ``replay``. Docs: docs/real-arm.md.
"""
