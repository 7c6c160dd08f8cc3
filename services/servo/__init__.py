"""The visual servo below the learned controller: from images alone, keep the object in the
middle of the view while the arm approaches, and at the top bring the gripper onto the goal pose
to a fraction of a roll step (the task where the object may stand anywhere).

* ``centring.py``: which pixels are the object (not the empty cell's colours), where their
  middle lies, and the table point a pixel shows;
* ``alignment.py``: how far the view at the top is turned and shifted against the goal image
  the cell recorded (photometric alignment, ECC).

No simulator here: images, label images, and the camera's frame as the arm's own joints give
it. The simulated cell (``services.env``) and a real cell's driver use the same code.
"""
