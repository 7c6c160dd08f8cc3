"""The task with the object anywhere (``AcchServoPrecise-v0``): what it adds to the paper's.

The object stands anywhere within the cell's placement radius of its place (40 mm for every
built-in object; ``services/world/cell.py``), at any roll; nothing of where it stands reaches the
controller but its images. Two servo loops, both from the images and the arm's own joint
readings (``services.servo``), run below the learned controller:

* **Centring**, at every frame of the approach: the object's pixels (the colours the empty cell
  does not show) have their middle somewhere in the view; the camera aims at the point that
  middle shows next (the arm can aim: pan and reach), so every view is the object in the middle,
  the views the controller learned from.
* **The fine phase**, at the top: the view is aligned with the goal image the cell recorded
  (its own camera, the object at its place, the grasp pose; ``services.servo.alignment``); the
  turn read (at most ``FINE_MAX_TURN_DEG`` a command: the approach may end a step or more off)
  and the grasp centre seen are the next command, until the view says the pose is within
  ``FINE_ROLL_DEG`` and ``FINE_OFFSET_MM`` of the goal, at most ``FINE_TRIES`` commands; a view that does not align (the object too far off the middle for
  the warp to find it) is centred on the object's pixels once first. Each command draws its own
  joint noise, and the last one ends unseen: after k commands a view within ``1 + RELAX k``
  times those bounds ends the phase, and a view that aligns poorly (below ``TRUST_SCORE``) is
  read for neither its turn nor its shift: the aim comes from the object's pixels; one whose
  shift puts the goal's disk clear of the view's (``FAR_SHIFT``), or whose turn lies farther from
  what the last command left than its noise can make (``SLIP_DEG``), does not align: ECC ran off. Correcting until the image says the pose is right goes below one
  command's noise, at the cost of the commands it takes.
* **Along a top that runs out of view** (stripes: the goal image fixes no shift along them,
  ``alignment.unseen_shift``), the aim keeps what the last command aimed at, and the object's
  middle there is read once, first, with the camera turned until that direction lies along the
  image's diagonal, where the whole image shows both ends (``_read_along``; where it shows one,
  the end and the image's edge bound the middle).

The learned approach's reward is the paper task's (the goal check of its last view at the top),
so the same rules learn it; the errors an episode reports are those after the fine phase.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np

from services.servo.alignment import align, unseen_shift
from services.servo.centring import (Background, middle_along, object_offset, outline_centre, ray_on_plane,
                                     seen_point)
from services.task import GOAL_ELEVATION_DEG

FINE_TRIES = 6           # the most commands of the fine phase
FINE_ROLL_DEG = 0.5      # ... which stops once the view is turned at most this much against the goal
FINE_OFFSET_MM = 2.5     # ... and the grasp centre this near the gripper's axis
FINE_MAX_TURN_DEG = 30.0  # ... each command turning at most this much
RELAX = 0.5              # after k commands, a view within (1 + RELAX k) times those bounds ends the phase
TRUST_SCORE = 0.85       # ... and only when the view aligns at least this well (turns read below it:
                         # p95 error 2.4 deg, 0.1-0.6 above it; 341 views of the spice box's phase)
START_STEP_DEG = 10.0   # the phase's first view: the turns its alignment may start from, every this many deg
SLIP_DEG = 10.0          # a later view read turned this much from what the last command left (20x the
                         # default joint noise) does not align: ECC ran off (the cereal box: 35 deg at a
                         # correlation of 0.997, from a view 0.25 deg and 0.7 mm off its goal)
FAR_SHIFT = 2.0          # a view read shifted this many disk radii from the goal (across a direction it
                         # fixes no shift along) does not align: the two disks do not meet (a cereal box's
                         # view 0.2 deg and 6 mm off its goal read 159 deg and 5 radii off, correlation 0.999)
EMPTY_VIEWS = [(e, r) for e in (0.0, 30.0, 60.0, 90.0) for r in (0.0, 90.0)]   # the empty cell, recorded
_BACKGROUNDS: dict[tuple, Background] = {}


def empty_view_name(elevation_deg: float, roll_deg: float) -> str:
    """The file a real cell keeps its empty view at one of ``EMPTY_VIEWS`` in (``servo --record-empty``)."""
    return f"empty-{elevation_deg:02.0f}-{roll_deg:03.0f}.png"


EMPTY_VIEW_NAMES = tuple(empty_view_name(e, r) for e, r in EMPTY_VIEWS)


def _along_from(point: np.ndarray, source: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``point`` (table plane, x, y) with its component along the unit direction ``w`` taken
    from ``source``."""
    return point + float(np.dot(source - point, w)) * w


class PreciseServo:
    """The task's additions to an ``AcchServoEnv`` (see the module docstring)."""

    def __init__(self, env):
        self.env = env
        physics = env.physics
        self.radius_mm = physics.layout.placement_radius_m * 1000.0
        self.focal_px = (physics.image_size / 2.0) / math.tan(math.radians(float(physics.model.cam_fovy[physics._cam_id])) / 2.0)
        self.disk_px = math.sqrt(float(env.mask.sum()) / math.pi)   # the camera's disk's radius
        self.aim_mm = np.zeros(2)
        self.background = self._background()
        self.fine_steps = 0
        self.aligned = False
        self._goal: tuple | None = None          # (what it was recorded under, the goal image)
        self._hand: tuple | None = None          # (which goal image, (the grasp centre's pixel in it, its unseen shift))
        self._cell_hand: tuple | None = None     # ... in a real cell's goal image (and its unseen shift)

    def _background(self) -> Background:
        """The empty cell's labels, recorded once per object and view (its turntable and beyond,
        through the ideal camera under the scene's light)."""
        env = self.env
        key = (env.object.digest, env.view_digest)
        if key not in _BACKGROUNDS:
            views = []
            with env.physics.nominal_cell(scene_light=True) as physics:
                for elevation, roll in EMPTY_VIEWS:
                    physics.move_to(elevation, roll)
                    views.append(env.labels(physics.render_empty()))
            _BACKGROUNDS[key] = Background.learn(views, env.mask, env.n_colors)
        return _BACKGROUNDS[key]

    def learn_cell(self, empty_images, goal_image) -> None:
        """A real cell's own records (``acch-servo servo --record-empty``, ``--record-goal``): its
        empty views (``EMPTY_VIEWS``) instead of the simulated cell's, its turntable and beyond
        being its own; and where its goal image shows the grasp centre, read once before the arm
        moves rather than at the first top."""
        env = self.env
        if empty_images:
            self.background = Background.learn([env.labels(image) for image in empty_images], env.mask, env.n_colors)
        if goal_image is not None:
            self._cell_hand = None
            self._cell_hand = self._goal_reading(goal_image)

    # -- an episode -------------------------------------------------------------------------
    def draw_placement(self, rng: np.random.Generator, given=None) -> tuple[float, float]:
        """Where the object stands this episode: ``given`` (mm, x, y), or uniform in the disk."""
        if given is not None:
            return tuple(float(v) for v in given)
        r, a = self.radius_mm * math.sqrt(rng.random()), rng.uniform(0.0, 2.0 * math.pi)
        return float(r * math.cos(a)), float(r * math.sin(a))

    def reset(self) -> None:
        self.aim_mm = np.zeros(2)          # the arm looks at the object's place first
        self.fine_steps, self.aligned = 0, False

    def centre(self, labels: np.ndarray) -> None:
        """After each frame: aim next where the object's middle is seen (unchanged when it is not)."""
        found = object_offset(labels, self.env.mask, self.background)
        if found is None:
            return
        physics = self.env.physics
        point = seen_point(physics.camera_frame(), found[0], found[1], self.focal_px, physics.camera_distance_m)
        self.aim_mm = self._aim_of(point)

    def _aim_of(self, point: np.ndarray) -> np.ndarray:
        """The aim (mm from the object's place) at a table point, kept within the arm's room."""
        physics = self.env.physics
        aim = (point[:2] - physics.pack_centre[:2]) * 1000.0
        reach = float(np.hypot(*aim))
        return aim if reach <= self.radius_mm else aim * (self.radius_mm / reach)

    # -- the fine phase -----------------------------------------------------------------------
    def goal_image(self) -> np.ndarray:
        """The goal image as this cell records it: its camera (mount and all) at the grasp pose of
        the object at its place and roll 0, noise-free, through the camera's lens and stream, as
        the episode reads its images (``AcchServoEnv.reference_of``)."""
        env = self.env
        if env.cell is not None:            # a real cell: the image it recorded (acch-servo servo --record-goal)
            return env.read_as_the_episode(env.cell.goal_image)
        under = (env.camera, env.light, None if env._tone_lut is None else env._tone_lut.tobytes())
        if self._goal is None or self._goal[0] != under:
            with env.physics.recording_cell() as physics:
                physics.set_object_roll(0.0)
                physics.move_to(GOAL_ELEVATION_DEG, env.goal_rolls(0.0)[0])
                self._goal = (under, env.reference_of(physics.render()))
        return self._goal[1]

    def fine(self, image: np.ndarray) -> np.ndarray:
        """The fine phase from the approach's last view at the top: returns the last view."""
        env = self.env
        goal = self.goal_image()
        period = env.object.symmetry_deg
        turned = self._residual(image, goal, period)
        if turned is not None and self._goal_reading(goal)[1] is not None:
            image, turned = self._read_along(image, goal, period, turned)
        centred = False
        for tried in range(FINE_TRIES):
            if turned is None:          # the view does not align with the goal: centre on the object once
                if centred:
                    return image
                centred = True
                self.centre(env.labels(image, env._gains))
                image = env.read_as_the_episode(env._command_and_see())
                self.fine_steps += 1
                turned = self._residual(image, goal, period)
                continue
            rotation, offset_mm, target, seen, score = turned
            trusted = score >= TRUST_SCORE
            if trusted and abs(rotation) <= FINE_ROLL_DEG and offset_mm <= FINE_OFFSET_MM:
                self.aligned = True
                return image
            # each command draws its own joint noise, and the last one ends unseen: the longer the
            # phase, the nearer a pose it keeps rather than gamble on one more
            wider = 1.0 + RELAX * tried
            if tried and trusted and abs(rotation) <= FINE_ROLL_DEG * wider and offset_mm <= FINE_OFFSET_MM * wider:
                return image
            # a view that aligns poorly is read for neither: no turn, and the aim from the object's
            # pixels (the turn and the shift of a poor alignment led a pose 1.3 mm off to 25 mm off)
            turn = float(np.clip(rotation, -FINE_MAX_TURN_DEG, FINE_MAX_TURN_DEG)) if trusted else 0.0
            roll = env.physics.achieved_pose().gripper_roll_deg - turn
            env.roll_deg = roll % 360.0
            if trusted:
                self.aim_mm = self._aim_of(target)
            else:
                self.centre(env.labels(image, env._gains))
            image = env.read_as_the_episode(env._command_and_see())
            self.fine_steps += 1
            turned = self._residual(image, goal, period, expected_deg=seen - turn)
        self.aligned = bool(turned is not None and turned[4] >= TRUST_SCORE and abs(turned[0]) <= FINE_ROLL_DEG
                            and turned[1] <= FINE_OFFSET_MM)
        return image

    def _residual(self, image: np.ndarray, goal: np.ndarray, period: float, expected_deg: float | None = None):
        """(turn against the nearest grasp, deg; the grasp centre's distance from the axis, mm;
        the grasp centre, world; the turn against the goal image itself; the alignment's
        correlation) as this view shows them;
        None when it does not align. The first view of the phase starts from every
        ``START_STEP_DEG`` of a turn (ranked photometrically: ``services.servo.alignment``); a
        later one from what the last command left (``expected_deg``: the turn read less the turn
        made)."""
        env = self.env
        starts = list(np.arange(-180.0, 180.0, START_STEP_DEG)) if expected_deg is None else [expected_deg]
        hand, unseen = self._goal_reading(goal)   # where the goal image shows the grasp centre
        seen_middle = outline_centre(env.labels(image, env._gains), env.mask, self.background)
        found = align(image, goal, env.mask, starts, None if seen_middle is None else (seen_middle, hand))
        if found is None or (expected_deg is not None and
                             abs(((found.rotation_deg - expected_deg + 180.0) % 360.0) - 180.0) > SLIP_DEG):
            return None             # ... or ECC ran off the turn the last command left
        physics = env.physics
        frame = physics.camera_frame()
        a = math.radians(found.rotation_deg)
        turn = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        grasp_px = np.asarray(found.offset_px) + turn @ np.asarray(hand)   # the goal's grasp centre, in view
        if unseen is not None:       # along it the view says nothing of the shift: no correction
            along = turn @ unseen
            grasp_px -= np.dot(grasp_px - hand, along) * along
        if math.hypot(*(grasp_px - hand)) >= FAR_SHIFT * self.disk_px:
            return None             # ECC ran off: where the goal fixes a shift, the two disks do not meet
        u, v = grasp_px
        seen = ray_on_plane(frame, u, v, self.focal_px, physics.top_z)           # ... and this view
        under = ray_on_plane(frame, hand[0], hand[1], self.focal_px, physics.top_z)
        axis = ray_on_plane(frame, 0.0, 0.0, self.focal_px, physics.top_z)
        if seen is None or under is None or axis is None:
            return None
        target = axis + (seen - under)          # the gripper's axis moved as the grasp centre moved in view
        if unseen is not None:
            target = self._aimed_along(target, frame, hand, along, under)
        rotation = ((found.rotation_deg + period / 2.0) % period) - period / 2.0
        return rotation, float(np.hypot(*(seen - under)[:2]) * 1000.0), target, found.rotation_deg, found.score

    def _read_along(self, image: np.ndarray, goal: np.ndarray, period: float, turned: tuple):
        """Where the object's middle lies along the direction the goal image fixes no shift (a top
        that runs out of the camera's disk there): the camera turned so that direction lies along
        the image's diagonal, which is 1.41x the disk's width, and the object's two ends read from
        the whole image (``centring.middle_along``); the aim takes that, and the camera turns back.
        Where the image's edge cuts one end, the middle lies at least halfway between the other
        and the edge: the aim moves that far when it aims short of it, and stays otherwise.
        Two commands; returns (the view turned back, its residual). Nothing changes when neither
        end is in view there (``turned``: the first view's residual)."""
        env, physics = self.env, self.env.physics
        hand, unseen = self._goal_reading(goal)
        seen_turn = turned[3]
        angle = math.degrees(math.atan2(unseen[1], unseen[0])) + seen_turn   # that direction, in this view
        delta = ((45.0 - angle + 45.0) % 90.0) - 45.0                       # the nearest diagonal
        before = physics.achieved_pose().gripper_roll_deg
        env.roll_deg = (before + delta) % 360.0
        diagonal = env.read_as_the_episode(env._command_and_see())
        self.fine_steps += 1
        made = ((physics.achieved_pose().gripper_roll_deg - before + 180.0) % 360.0) - 180.0
        a = math.radians(angle + made)
        direction = np.array([math.cos(a), math.sin(a)])
        read = middle_along(env.labels(diagonal, env._gains), self.background, direction)
        if read is not None:
            middle, beyond = read
            frame = physics.camera_frame()
            hand_px = np.asarray(hand, np.float64)
            on = hand_px + (middle - float(hand_px @ direction)) * direction     # the middle, in line with the axis
            seen = ray_on_plane(frame, on[0], on[1], self.focal_px, physics.top_z)
            under = ray_on_plane(frame, hand_px[0], hand_px[1], self.focal_px, physics.top_z)
            axis = ray_on_plane(frame, 0.0, 0.0, self.focal_px, physics.top_z)
            w = None if seen is None or under is None or axis is None else \
                self._world_direction(frame, hand_px, direction, under)
            target = None if w is None else _along_from(self._aimed(), (axis + (seen - under))[:2], w)
            # the aim along that direction only (across it the fine phase reads); where one end
            # runs past the image's edge the middle lies at least that far, so the aim moves
            # there only when that is farther than it aims now
            if target is not None and beyond * float(np.dot(target - self._aimed(), w)) >= 0.0:
                self.aim_mm = self._aim_of(target)
        env.roll_deg = (physics.achieved_pose().gripper_roll_deg - made) % 360.0
        image = env.read_as_the_episode(env._command_and_see())
        self.fine_steps += 1
        return image, self._residual(image, goal, period, expected_deg=seen_turn)

    def _aimed_along(self, target: np.ndarray, frame, hand, along: np.ndarray, under: np.ndarray) -> np.ndarray:
        """``target`` with its component along the direction the goal image fixes no shift
        (``along``, this view's px) put back where the last command aimed, not where this view's
        axis lies: the view's axis carries that command's joint noise, which the image cannot see
        along there, and keeping it would add the next command's noise to it."""
        w = self._world_direction(frame, hand, along, under)
        if w is None:
            return target
        out = np.array(target, np.float64)
        out[:2] = _along_from(out[:2], self._aimed(), w)
        return out

    def _aimed(self) -> np.ndarray:
        """The table point (x, y, world) the last command aimed at."""
        return self.env.physics.pack_centre[:2] + self.aim_mm / 1000.0

    def _world_direction(self, frame, hand, along: np.ndarray, under: np.ndarray) -> np.ndarray | None:
        """The table-plane direction (unit, world) that the view's direction ``along`` (px) from
        the axis's pixel ``hand`` shows at the object's top (``under``: where ``hand`` shows it)."""
        ahead = ray_on_plane(frame, hand[0] + 10.0 * along[0], hand[1] + 10.0 * along[1], self.focal_px,
                             self.env.physics.top_z)
        if ahead is None:
            return None
        w = (ahead - under)[:2]
        norm = float(np.hypot(*w))
        return None if norm <= 0.0 else w / norm

    def _goal_reading(self, goal: np.ndarray) -> tuple[tuple[float, float], np.ndarray | None]:
        """Where the goal image shows the grasp centre (px right and down of its centre), and the
        direction along which it fixes no shift (``alignment.unseen_shift``; None: none).

        The grasp centre's pixel is the middle of the object's top there, as the centring finds
        it. The camera looks down the gripper's axis only as well as it was mounted; at the grasp
        pose the axis passes through the grasp centre, so this pixel is where the gripper's axis
        is seen, mount and all (the image centre for a perfect mount)."""
        if self.env.cell is not None and self._cell_hand is not None:
            return self._cell_hand            # a real cell's goal image, read once (learn_cell)
        key = hashlib.blake2b(np.ascontiguousarray(goal).tobytes(), digest_size=8).digest()
        if self._hand is None or self._hand[0] != key:
            hand = outline_centre(self.env.labels(goal), self.env.mask, self.background) or (0.0, 0.0)
            self._hand = (key, (hand, unseen_shift(goal, self.env.mask)))
        return self._hand[1]
