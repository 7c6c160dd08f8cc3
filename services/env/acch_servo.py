"""``AcchServo-v0``: the visual-servoing task (``services.task``) on the Katana physics
(``services/world/physics.py``) as a Gymnasium environment. What it returns is what is learned from: the
actors publish its rewards, step cost included, and the learner adds nothing.

## Observation Space
The ACCH (``Box(0, 1, (2100,), float32)``, sums to 1) of the gripper camera's 200x200 image,
over the camera's disk of view. The arm's pose is (gripper elevation, gripper roll); each
action changes it, inverse kinematics gives the joint angles, the physics adds Gaussian noise
to every joint (``joint_noise_deg``, 0.5 by default), and the camera renders from there.

## Action Space
``Discrete(5)``: the table in ``services/task/actions.py`` (turn +-5 deg in place; rise 5 deg, turning 0 or
+-5).

## Rewards
+1 for the goal, -1 for a crash, 0 otherwise, minus ``rewards.step_cost`` on every step (0.03
by default; ``task.PAPER_REWARDS`` has none). Judged from the images alone.

## Episode End
It starts at elevation 0, roll 0 (as in the paper's tests) with the object at
``options["object_roll_deg"]`` (uniform in [0, 360) when not given). It terminates when the
elevation reaches 90: **goal** when the final image is turned by at most ``goal_tolerance_deg``
against the goal image (rendered noise-free at elevation 90, gripper roll = object roll), as
read from the two images' ACCHs (against the nearest grasp's goal image), else **crash**. Truncation after ``max_steps`` (100).

## Camera and placement
``camera`` (``camera.CameraSettings`` or a dict of its fields; default the ideal camera) puts
what a real camera adds between the render and the observation: read and shot noise, defocus
and motion blur, JPEG, tone curve, exposure, white balance, vignetting, and a mount tilted or
shifted off the gripper's axis (the table in ``camera.py`` says which real behaviour each
stands for). ``placement_offset_mm`` stands the pack (and the turntable's centre) off its
nominal place; the kinematics still aim at the nominal centre. The goal image stays the
nominal cell's (ideal camera, nominal place): the reference a cell records once. The errors
are the gripper's own (its roll against the pack's), whatever the camera shows.
``smoothing_px`` blurs the image (Gaussian sigma) before its colours are labelled, and
``tone_correction`` reads the camera's tone curve from each episode's first image and undoes
it (both off by default; both change the labels, so ``view_digest`` names them).

The half-turn symmetry: seen from above, gripper roll r and r + 180 give the same image turned
by half a turn, whose ACCHs are identical, and a parallel gripper grasps the box equally well at
both. So the goal is gripper roll = object roll modulo 180 deg, and ``roll_error_deg`` is the
grasp error in [0, 90]; ``roll_error_360_deg`` is the paper's literal error in [0, 180].

## The object
``object``: a built-in object's name (``builtin_objects.py``; default the milk pack), a folder
holding ``object.json`` (``objects.py``), or a ``SceneObject``. The goal gripper roll lines the
gripper's fingers up with the object's grasp axis, modulo the grasp's symmetry (180 for a box,
90 for a square footprint, 60 for a hexagonal tin): ``goal_rolls`` lists them within a half
turn, the goal check takes the nearest, and ``roll_error_deg`` is the distance to it (in [0,
symmetry / 2]). ``camera_distance_m`` (default: the object's framing, ``cell.py``) is how far the
camera looks from. Three things are derived per object (a built-in carries them): the goal
tolerance (``derived_tolerance``), whether the tone read is trusted (``tone_trusted``) and the
angular harmonic a codebook of its states reads rotations from (``state_harmonic``).
"""

from __future__ import annotations

import math

import cv2
import gymnasium as gym
import numpy as np

from services.acch.constancy import DEFAULT_METHOD as DEFAULT_CONSTANCY
from services.acch.constancy import PaletteConstancy
from services.acch.smoothing import gaussian_blur
from services.acch import (DEFAULT_RADIUS, acch, acch_length, coherence, cross_color_part, disk_mask,
                           distance, rotation_deg)

from services.acch.codebook import harmonic_for
from services.task.actions import ACTIONS_DEG, N_ACTIONS, ROLL_STEP_DEG
from services.world.camera import IDEAL as IDEAL_CAMERA
from services.world.camera import NEUTRAL as CAMERA_NEUTRAL
from services.world.camera import CameraSettings
from services.world.camera import apply as camera_image
from services.world.light import DEFAULT_LIGHT
from services.world.palette_cache import install_constancy_table, scene_palette
from services.world.physics import KatanaPhysics
from .precise import PreciseServo
from .tasks import TASKS
from .view import view_digest
from services.task import (DEFAULT_GOAL_TOLERANCE_DEG, DEFAULT_JOINT_NOISE_DEG, DEFAULT_MAX_STEPS,  # noqa: F401
                   GOAL_ELEVATION_DEG, GoalCheck, Rewards, roll_error_deg)

_TOLERANCES: dict[tuple[str, str], float] = {}   # (object digest, view digest) -> derived goal tolerance
_TONE_TRUSTED: dict[tuple, bool] = {}             # (object, palette, smoothing) -> the tone read can be trusted
_HARMONICS: dict[tuple[str, str], int] = {}       # (object digest, view digest) -> the codebook's harmonic
TONE_REREAD_FRAMES = 4   # an unsettled tone curve is read again every 4th frame (the arm has risen
TONE_READS = 4           # or turned since), from at most 4 images in all
GOAL_IMAGES_KEPT = 360   # goal images kept rendered (to be read through each episode's camera): an
                         # actor's whole shard of whole-degree rolls (120 kB each)
_STILL_RNG = np.random.default_rng(0)   # a still reference draws nothing (no noise, no motion blur)


class AcchServoEnv(gym.Env):
    """Gymnasium environment; see the module docstring for the task and the action table."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None,
                 joint_noise_deg: float = DEFAULT_JOINT_NOISE_DEG,
                 max_steps: int = DEFAULT_MAX_STEPS,
                 goal_tolerance_deg: float | None = None,
                 rewards: Rewards | None = None,
                 camera_distance_m: float | None = None, object=None,
                 n_colors: int = 20, n_angle_bins: int = 10, radius: float = DEFAULT_RADIUS,
                 light=DEFAULT_LIGHT, color_constancy: str = DEFAULT_CONSTANCY,
                 camera: CameraSettings | dict | None = None, placement_offset_mm=(0.0, 0.0),
                 smoothing_px: float = 0.0, tone_correction: bool = False, task: str = "paper",
                 placement_radius_mm: float | None = None):
        if task not in TASKS:
            raise ValueError(f"task must be one of {', '.join(TASKS)}, got {task!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if not (math.isfinite(joint_noise_deg) and joint_noise_deg >= 0):
            raise ValueError(f"joint_noise_deg must be a finite number >= 0, got {joint_noise_deg!r}")
        if not (isinstance(max_steps, (int, np.integer)) and max_steps >= 1):
            raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}")
        if goal_tolerance_deg is not None and not (math.isfinite(goal_tolerance_deg) and 0 < goal_tolerance_deg <= 90):
            raise ValueError(f"goal_tolerance_deg must be a number of degrees in (0, 90], got {goal_tolerance_deg!r}")
        self.set_view(smoothing_px, tone_correction)
        self.render_mode = render_mode
        self.joint_noise_deg = float(joint_noise_deg)
        self.max_steps = int(max_steps)
        self.goal_check = GoalCheck(tolerance_deg=DEFAULT_GOAL_TOLERANCE_DEG)
        self.rewards = rewards or Rewards()
        self.n_colors, self.n_angle_bins, self.radius = n_colors, n_angle_bins, radius
        self.task = task
        self.physics = KatanaPhysics(camera_distance_m=camera_distance_m, object=object, anywhere=task == "precise")
        self.object = self.physics.object
        self.palette, self.palette_path = scene_palette(self.physics, n_colors)
        self.mask = disk_mask(self.physics.image_size)
        self.constancy = PaletteConstancy(self.palette, self.mask, color_constancy, self.physics.light_headroom())
        install_constancy_table(self.constancy, self.palette_path)
        self._goal_features: dict[tuple, np.ndarray] = {}
        self._episode_goal_features: dict[tuple, np.ndarray] = {}   # as an ideal camera records them
        self._goal_images: dict[tuple, np.ndarray] = {}   # the latest GOAL_IMAGES_KEPT rendered
        self.set_light(light)
        self.set_camera(camera)
        self.set_placement(placement_offset_mm)
        if goal_tolerance_deg is None:
            goal_tolerance_deg = self.derived_tolerance()
        self.goal_check = GoalCheck(tolerance_deg=float(goal_tolerance_deg))
        self.servo = PreciseServo(self) if task == "precise" else None
        self.cell = None      # a real cell (services/cell): commands go to its arm, images come from its camera
        self.placement_radius_mm = self._placement_radius(placement_radius_mm)
        n_bins = acch_length(n_colors, n_angle_bins)
        self.observation_space = gym.spaces.Box(0.0, 1.0, shape=(n_bins,), dtype=np.float32)
        self.action_space = gym.spaces.Discrete(N_ACTIONS)
        self._image: np.ndarray | None = None
        self.raw_image: np.ndarray | None = None   # the last image as the camera gave it (before the tone correction)
        self.final_view: np.ndarray | None = None   # the goal check's ACCH of the last episode's end
        self._started = False
        self.object_roll_deg = 0.0
        self.elevation_deg = 0.0  # commanded
        self.roll_deg = 0.0       # commanded
        self.steps = 0

    def _placement_radius(self, given: float | None) -> float:
        """How far from its place the object stands at random each episode (mm): the precise
        task's whole disk by default (``given``: at most that); the paper's task: 0 (the object
        at ``set_placement``'s offset)."""
        room = self.servo.radius_mm if self.servo is not None else 0.0
        if given is None:
            return room
        if not (isinstance(given, (int, float, np.integer, np.floating)) and math.isfinite(given) and 0 <= given <= room):
            raise ValueError(f"placement_radius_mm must be a number of mm in 0..{room:g} (the arm's room to aim "
                             f"around {self.object.name}'s place{'' if room else ' in the paper task: none'}), got {given!r}")
        return float(given)

    @property
    def view_digest(self) -> str:
        """What the states were labelled with: the palette's digest, and with it the image's
        smoothing and tone correction when they are on (a checkpoint made under other settings
        would not match; eval refuses it in one sentence)."""
        return view_digest(self.palette.digest, self.smoothing_px, self.tone_correction)

    # -- the camera ---------------------------------------------------------------------
    def set_light(self, light=DEFAULT_LIGHT) -> None:
        """Multiply the scene light's colour by (R, G, B); ValueError for anything else."""
        self.physics.set_light(light)
        self.light = self.physics.light
        self._goal_features.clear()
        self._episode_goal_features.clear()
        self._goal_images.clear()

    def set_camera(self, camera: CameraSettings | dict | None = None) -> None:
        """The camera's image effects and mount (``camera.py``; None: the ideal camera);
        ValueError for anything out of range."""
        if isinstance(camera, dict):
            camera = CameraSettings(**camera)
        self.camera = camera or IDEAL_CAMERA
        self.physics.set_mount(self.camera.mount_tilt_deg, self.camera.mount_offset_mm)

    def set_placement(self, offset_mm=(0.0, 0.0)) -> None:
        """Stand the pack ``offset_mm`` (x, y, mm) off its nominal place. The paper's task: the
        arm still aims at the nominal centre. The precise task: where the object stands in the
        episodes that draw none (``placement_radius_mm`` 0), the arm aiming where it sees it."""
        self.physics.set_placement(offset_mm)
        self.placement_offset_mm = self.physics.placement_offset_mm

    def labels(self, rgb: np.ndarray, gains: np.ndarray | None = None) -> np.ndarray:
        """Palette labels of an image after colour constancy (``gains``: a correction already
        estimated; otherwise estimated from this image alone, as the labels see it: smoothed)."""
        return self._labelled(self._smoothed(rgb), gains)

    def _labelled(self, smoothed: np.ndarray, gains: np.ndarray | None = None) -> np.ndarray:
        if gains is None:
            gains = self.constancy.estimate(smoothed)
        return self.palette.labels(self.constancy.correct(smoothed, gains))

    def _smoothed(self, rgb: np.ndarray) -> np.ndarray:
        if not self.smoothing_px:
            return rgb
        return gaussian_blur(rgb, self.smoothing_px)

    def observe(self, rgb: np.ndarray, gains: np.ndarray | None = None) -> np.ndarray:
        """The state: ACCH of the camera's disk of view, with this env's palette and settings."""
        return self._state(self.labels(rgb, gains))

    def _state(self, labels: np.ndarray) -> np.ndarray:
        self._labels = labels
        return acch(labels, self.n_colors, self.n_angle_bins, self.radius, self.mask)

    def goal_features(self, rgb: np.ndarray, gains: np.ndarray | None = None) -> np.ndarray:
        """What the goal check compares: a finer ACCH of the camera's disk."""
        check = self.goal_check
        return acch(self.labels(rgb, gains), self.n_colors, check.n_angle_bins, check.radius, self.mask)

    def goal_rolls(self, object_roll_deg: float) -> list[float]:
        """The gripper rolls that grasp the object at ``object_roll_deg``, within a half turn (the
        ACCH's own symmetry): the grasp axis's, and every turn by the object's symmetry after it."""
        first = object_roll_deg + self.object.grasp_offset_deg
        return [(first + k * self.object.symmetry_deg) % 360.0 for k in range(int(round(180.0 / self.object.symmetry_deg)))]

    def goal_comparison(self, rgb: np.ndarray, object_roll_deg: float) -> tuple[float, float, float]:
        """(rotation in deg, cross-colour L1 distance, coherence) of an image against the goal
        image; the goal check reads the rotation and the coherence (``GoalCheck``). For an
        object with more than one grasp in a half turn: against the goal image of the grasp it
        is nearest to, the rotation read modulo the symmetry period and the coherence from the
        harmonic that period repeats in (``rotation_deg``'s and ``coherence``'s ``period``: a
        square top's outline is the same after a quarter turn, and its first harmonics are
        mostly noise)."""
        n, bins, period = self.n_colors, self.goal_check.n_angle_bins, self.object.symmetry_deg
        # the episode's own image keeps the episode's correction (estimated once, in _move); the
        # goal image is then the reference this episode's camera records and is read as its own
        # images are (``reference_of``)
        episode = rgb is self._image
        mine = self.goal_features(rgb, self._gains if episode else None)
        if episode:
            self.final_view = mine     # what an actor sends with the episode's last transition
        turned, goal = min(((rotation_deg(mine, goal, n, bins, period), goal) for goal in
                            (self._goal_of(object_roll_deg, g, episode) for g in self.goal_rolls(object_roll_deg))),
                           key=lambda found: abs(found[0]))
        return (turned, distance(cross_color_part(mine, n, bins), cross_color_part(goal, n, bins), "l1"),
                coherence(mine, goal, n, bins, period))

    def _move(self) -> np.ndarray:
        """Command the pose (where the servo aims, in the precise task), see, and the state;
        the precise task's servo centres from what it saw."""
        self._command_and_see()
        obs = self.perceive(self._image)
        if self.servo is not None:
            self.servo.centre(self._labels)
        return obs

    def set_cell(self, cell) -> None:
        """Drive a real cell instead of the simulated one: each pose's joints (this arm model's
        kinematics) go to ``cell.move_and_see(joints, physics)``, which moves the arm, sets
        ``physics`` to the joints it measured and returns its camera's next image; the goal
        image of the fine phase is the one the cell recorded (``cell.goal_image``). Nothing of
        the simulated object is used, and the errors the env reports are unknown (NaN). The
        precise task's centring tells the object from the cell's own empty views
        (``cell.empty_images``) where the cell has them, and the fine phase reads where its goal
        image shows the grasp centre once, here."""
        self.cell = cell
        if self.servo is not None:
            self.servo.learn_cell(getattr(cell, "empty_images", None), getattr(cell, "goal_image", None))

    def _command_and_see(self) -> np.ndarray:
        """Command the pose, with its joint noise, and the camera's image of it (not yet read)."""
        aim = (0.0, 0.0) if self.servo is None else self.servo.aim_mm
        if self.cell is not None:
            joints = self.physics.inverse_kinematics(self.elevation_deg, self.roll_deg, aim)
            self._image = self.raw_image = self.cell.move_and_see(joints, self.physics)
            return self._image
        self.physics.move_to(self.elevation_deg, self.roll_deg, self.joint_noise_deg, self.np_random, aim_mm=aim)
        self._image = self.raw_image = camera_image(self.physics.render(), self.camera, self.np_random)
        return self._image

    def set_view(self, smoothing_px: float = 0.0, tone_correction: bool = False) -> None:
        """How images become labels from now on: a Gaussian blur of ``smoothing_px`` before
        labelling, and the tone curve read from each episode's first views (``_read_tone``) and
        undone."""
        if not (math.isfinite(smoothing_px) and 0 <= smoothing_px <= 5):
            raise ValueError(f"smoothing_px must be a Gaussian sigma in 0..5 px, got {smoothing_px!r}")
        self.smoothing_px = float(smoothing_px)
        self.tone_correction = bool(tone_correction)
        for kept in ("_goal_features", "_episode_goal_features"):    # labelled under the view of before
            getattr(self, kept, {}).clear()
        self.new_view()

    def new_view(self) -> None:
        """A new episode: the next image's tone curve and light are read afresh."""
        self._gains: np.ndarray | None = None   # this episode's colour correction so far
        self._tone: float | None = None         # and its tone-curve exponent, when corrected
        self._tone_lut: np.ndarray | None = None   # the table that undoes it (None: nothing to undo)
        self._tone_evidence: dict[float, float] = {}   # summed over the images read for it
        self._tone_reads, self._tone_settled, self._frames = 0, False, 0

    def perceive(self, image: np.ndarray) -> np.ndarray:
        """Everything between a camera image and the state: the tone correction, the colour
        constancy (both read from the episode's first image, refined after), the smoothing,
        the palette labels and the ACCH. What a real cell runs on each frame of its camera."""
        smoothed = None
        if self.tone_correction:
            if not self._tone_settled and self._frames % TONE_REREAD_FRAMES == 0:
                smoothed = self._smoothed(image)     # read as the labels will see it
                self._read_tone(smoothed)
            if self._tone_lut is not None:
                image, smoothed = cv2.LUT(image, self._tone_lut), None
        self._frames += 1
        self._image = image
        # the light stays through an episode: its first image gets the full search, later ones
        # refine the correction from there. Read from the image as the labels see it (smoothed):
        # a sensor's noise on a mostly white object otherwise fits a light 3x too dark
        # (docs/objects.md)
        if smoothed is None:
            smoothed = self._smoothed(image)
        self._gains = self.constancy.estimate(smoothed, self._gains)
        return self._state(self._labelled(smoothed, self._gains))

    def _read_tone(self, smoothed: np.ndarray) -> None:
        """The tone curve from the episode's first image (``smoothed``, as the labels will see
        it); when a curve bending the other way fits that image nearly as well, from it and the
        images every ``TONE_REREAD_FRAMES`` frames after, at most ``TONE_READS`` in all. The
        curve stays through the episode once settled."""
        evidence = self.constancy.tone_evidence(smoothed) if self.tone_trusted() else None
        if evidence is not None:
            for t, e in evidence.items():
                self._tone_evidence[t] = self._tone_evidence.get(t, 0.0) + e
            self._tone_reads += 1
        tone, settled = (self.constancy.decide_tone(self._tone_evidence, self._tone_reads)
                         if self._tone_reads else (1.0, True))
        self._tone_settled = settled or self._tone_reads >= TONE_READS
        if tone != self._tone:
            if self._tone is not None:
                self._gains = None      # another curve: the light is read afresh under it
            self._tone = tone
            self._tone_lut = (None if tone == 1.0 else np.clip(
                np.rint(255.0 * (np.arange(256) / 255.0) ** tone), 0, 255).astype(np.uint8))

    def tone_trusted(self) -> bool:
        """Whether the tone read can be trusted on this object: it reads no curve on the ideal
        camera's own start views (elevation 0, object rolls 0, 20, .., 340, the scene's light).
        On an object whose colours lie along one line of brightness (mostly white, or shades of
        one colour) a darker light and a tone curve fit alike, and it would read a curve where
        there is none: there the tone correction stays off (docs/objects.md). Once a process per
        object and view (a built-in object carries it, measured under the default view)."""
        if self.object.calibration is not None:
            return self.object.calibration[1]
        key = (self.object.digest, self.palette.digest, self.smoothing_px)
        if key not in _TONE_TRUSTED:
            trusted = True
            with self.physics.nominal_cell(scene_light=True) as physics:
                for object_roll in range(0, 360, 20):
                    physics.set_object_roll(object_roll)
                    physics.set_joints(physics.inverse_kinematics(0.0, 0.0))
                    evidence = self.constancy.tone_evidence(self._smoothed(physics.render()))
                    if evidence is not None and self.constancy.decide_tone(evidence, 1)[0] != 1.0:
                        trusted = False
                        break
            _TONE_TRUSTED[key] = trusted
        return _TONE_TRUSTED[key]

    def goal_image(self, object_roll_deg: float, gripper_roll_deg: float | None = None) -> np.ndarray:
        """The goal view as rendered: the ideal camera on its mount and the object at its
        nominal place, under the scene's light as it is now; noise-free, elevation 90, the
        gripper roll lined up with the grasp axis (``gripper_roll_deg``: one of ``goal_rolls``;
        default the first). An episode's goal check sees it through the episode's camera
        (``reference_of``).

        Leaves the arm, the object, the mount and the placement as they were."""
        if gripper_roll_deg is None:
            gripper_roll_deg = self.goal_rolls(object_roll_deg)[0]
        with self.physics.nominal_cell() as physics:
            physics.set_object_roll(object_roll_deg)
            physics.set_joints(physics.inverse_kinematics(GOAL_ELEVATION_DEG, gripper_roll_deg))
            return physics.render()

    def reference_of(self, goal_rgb: np.ndarray) -> np.ndarray:
        """The goal image as this episode's camera records it and as the episode reads its own
        images: through the camera's lens, response and stream (vignetting, defocus, exposure,
        white balance, gamma, JPEG; no noise and no motion blur: a reference is averaged over
        still frames), then the episode's tone correction. The ideal camera's is the render."""
        still = self.camera.model_copy(update={"read_noise": 0.0, "shot_noise_e": 0.0, "motion_blur_px": 0.0})
        image = camera_image(goal_rgb, still, _STILL_RNG)
        return image if self._tone_lut is None else cv2.LUT(image, self._tone_lut)

    def _goal_of(self, object_roll_deg: float, gripper_roll_deg: float, episode: bool = False) -> np.ndarray:
        """The goal image's features: ``episode``, the reference this episode's camera records,
        labelled with the episode's colour correction (``reference_of``; a reference read with a
        correction of its own strays where the top's colours are not the side's: a white top);
        else the render, labelled with a correction read from it alone. Kept for the next time
        where the reference is the render itself (an ideal camera, no tone curve to undo)."""
        key = (round(object_roll_deg % 360.0, 6), round(gripper_roll_deg % 360.0, 6))
        if episode:
            kept = self.camera_is_ideal() and self._tone_lut is None
            feature_key = (key, None if self._gains is None else self._gains.tobytes())
            if kept and feature_key in self._episode_goal_features:
                return self._episode_goal_features[feature_key]
            features = self.goal_features(self.reference_of(self._goal_image_of(key)), self._gains)
            if kept:
                if len(self._episode_goal_features) >= 720:
                    self._episode_goal_features.clear()
                self._episode_goal_features[feature_key] = features
            return features
        if key not in self._goal_features:
            if len(self._goal_features) >= 720:
                self._goal_features.clear()
            self._goal_features[key] = self.goal_features(self._goal_image_of(key))
        return self._goal_features[key]

    def _goal_image_of(self, key: tuple[float, float]) -> np.ndarray:
        """The goal image at (object roll, gripper roll), the latest ``GOAL_IMAGES_KEPT`` kept."""
        if key not in self._goal_images:
            if len(self._goal_images) >= GOAL_IMAGES_KEPT:
                self._goal_images.pop(next(iter(self._goal_images)))
            self._goal_images[key] = self.goal_image(*key)
        return self._goal_images[key]

    def camera_is_ideal(self) -> bool:
        """No image effect (a mount off the axis moves the camera, but is no effect on the image)."""
        return all(getattr(self.camera, k) == v for k, v in CAMERA_NEUTRAL.items() if not k.startswith("mount"))

    def derived_tolerance(self) -> float:
        """The goal check's tolerance for this object: 2.5 deg (half a roll step), unless the
        rotation read from its top views is off by more than a tenth (an oval lid's smooth rim
        reads 3.8 deg for a true 5): then 2.5 deg as this object reads it (docs/objects.md).
        Read noise-free at object rolls 0, 60 and 120 under the scene's own light; once a process
        per object and view (a built-in object carries it, measured under the default view)."""
        if self.object.calibration is not None:
            return self.object.calibration[0]
        key = (self.object.digest, self.view_digest)
        if key not in _TOLERANCES:
            n, bins = self.n_colors, self.goal_check.n_angle_bins
            reads = []
            with self.physics.nominal_cell(scene_light=True):
                for roll in (0.0, 60.0, 120.0):
                    goal_roll = self.goal_rolls(roll)[0]
                    turned = self.goal_features(self.goal_image(roll, goal_roll + 5.0))
                    goal = self.goal_features(self.goal_image(roll, goal_roll))
                    reads.append(abs(rotation_deg(turned, goal, n, bins, self.object.symmetry_deg)) / 5.0)
            scale = float(np.median(reads))
            _TOLERANCES[key] = (DEFAULT_GOAL_TOLERANCE_DEG if abs(scale - 1.0) <= 0.1
                                else round(DEFAULT_GOAL_TOLERANCE_DEG * scale, 2))
        return _TOLERANCES[key]

    def state_harmonic(self) -> int:
        """The angular harmonic the codebook reads rotations from on this object
        (``services.acch.codebook.harmonic_for``): the first, unless under it one top pose's
        views lie farther apart than the codebook's threshold (a square white lid carries almost
        none of it: 2) or a roll step's do not. Read at object rolls 0, 20, .., 160 through the
        ideal camera under the scene's light, each top view after its start view's light read,
        a pose seen again with the default joint noise; once a process per object and view (a
        built-in object carries it, measured under the default view)."""
        if self.object.calibration is not None:
            return self.object.calibration[2]
        key = (self.object.digest, self.view_digest)
        if key not in _HARMONICS:
            rng, views = np.random.default_rng(0), []
            with self.physics.nominal_cell(scene_light=True) as physics:
                for roll in range(0, 180, 20):
                    physics.set_object_roll(roll)
                    physics.move_to(0.0, 0.0)
                    gains = self.constancy.estimate(self._smoothed(physics.render()), None)
                    goal_roll, row = self.goal_rolls(roll)[0], []
                    for gripper_roll, noise in ((goal_roll, 0.0), (goal_roll, DEFAULT_JOINT_NOISE_DEG),
                                                (goal_roll + ROLL_STEP_DEG, 0.0)):
                        physics.move_to(GOAL_ELEVATION_DEG, gripper_roll, noise, rng)
                        smoothed = self._smoothed(physics.render())
                        row.append(self._state(self._labelled(smoothed, self.constancy.estimate(smoothed, gains))))
                    views.append(row)
            _HARMONICS[key] = harmonic_for(views)[0]
        return _HARMONICS[key]

    def roll_error(self, gripper_roll_deg: float, object_roll_deg: float) -> tuple[float, float]:
        """(grasp error in [0, symmetry / 2], the paper's literal error in [0, 180]): the gripper
        roll against the nearest grasp, and against the object's roll turned by the grasp axis."""
        goal = object_roll_deg + self.object.grasp_offset_deg
        return (roll_error_deg(gripper_roll_deg, goal, self.object.symmetry_deg),
                roll_error_deg(gripper_roll_deg, goal, 360.0))

    # -- Gymnasium API ------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        known = {"object_roll_deg", "placement_offset_mm"}
        unknown = set(options) - known
        if unknown:
            raise ValueError(f"unknown reset option(s) {sorted(unknown)}; the options are {', '.join(sorted(known))}")
        roll = options.get("object_roll_deg")
        if roll is None:
            roll = float(self.np_random.uniform(0.0, 360.0))
        try:
            roll = float(roll)
        except (TypeError, ValueError):
            raise ValueError(f"object_roll_deg must be a number of degrees, got {roll!r}") from None
        if not math.isfinite(roll):
            raise ValueError(f"object_roll_deg must be a finite number of degrees, got {roll!r}")
        self.object_roll_deg = roll % 360.0
        self.physics.set_object_roll(self.object_roll_deg)
        if self.servo is not None:
            self._place(options.get("placement_offset_mm"))
        elif options.get("placement_offset_mm") is not None:
            self.set_placement(options["placement_offset_mm"])     # the paper's task: the arm aims at the place
        self._started = True
        self.elevation_deg, self.roll_deg, self.steps = 0.0, 0.0, 0
        self.new_view()
        self.final_view = None
        obs = self._move()
        return obs, self._info(None, None)

    def step(self, action):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        if not (isinstance(action, (int, np.integer)) and 0 <= int(action) < N_ACTIONS):
            raise ValueError(f"action must be an integer in 0..{N_ACTIONS - 1} (see the action table "
                             f"in services/task/actions.py), got {action!r}")
        d_elevation, d_roll = ACTIONS_DEG[int(action)]
        self.elevation_deg = min(GOAL_ELEVATION_DEG, self.elevation_deg + d_elevation)
        self.roll_deg = (self.roll_deg + d_roll) % 360.0
        self.steps += 1
        obs = self._move()
        terminated = self.elevation_deg >= GOAL_ELEVATION_DEG
        comparison = None
        outcome = None
        reward = self.rewards.intermediate
        if terminated and self.cell is not None:       # a real cell: no simulated goal to judge by
            outcome, reward = "top", 0.0
            if self.servo is not None:
                self.servo.fine(self._image)
        elif terminated:
            comparison = self.goal_comparison(self._image, self.object_roll_deg)
            outcome = "goal" if self.goal_check.is_goal(comparison[0], comparison[2]) else "crash"
            reward = self.rewards.goal if outcome == "goal" else self.rewards.crash
            if self.servo is not None:           # the precise task: the last fraction of a step, from the image
                self.servo.fine(self._image)
        truncated = not terminated and self.steps >= self.max_steps
        if truncated:
            outcome = "timeout"
        reward -= self.rewards.step_cost
        return obs, float(reward), terminated, truncated, self._info(outcome, comparison)

    def _place(self, given) -> None:
        """The precise task: the object where ``given`` puts it (x, y mm from its place; within
        the arm's room), else anywhere within ``placement_radius_mm``, drawn from the episode's
        generator; the arm's aim back at the object's place."""
        if given is not None:
            try:
                dx, dy = (float(v) for v in given)
            except (TypeError, ValueError):
                raise ValueError(f"placement_offset_mm must be x, y in mm, got {given!r}") from None
            room = self.servo.radius_mm
            if not (math.isfinite(dx) and math.isfinite(dy) and math.hypot(dx, dy) <= room + 1e-9):
                raise ValueError(f"placement_offset_mm {dx:g},{dy:g} lies {math.hypot(dx, dy):.1f} mm from "
                                 f"{self.object.name}'s place, beyond the {room:g} mm the arm can aim within")
            offset = (dx, dy)
        elif self.placement_radius_mm > 0:
            offset = self.servo.draw_placement(self.np_random)
            r = math.hypot(*offset)
            if r > self.placement_radius_mm:
                offset = tuple(v * self.placement_radius_mm / r for v in offset)
        else:
            offset = self.placement_offset_mm       # none drawn: where set_placement put it
        self.physics.set_placement(offset)
        self.servo.reset()

    def read_as_the_episode(self, image: np.ndarray) -> np.ndarray:
        """A camera image as this episode reads its images: with its tone curve undone."""
        return image if self._tone_lut is None else cv2.LUT(image, self._tone_lut)

    def render(self):
        if self.render_mode == "rgb_array":
            return None if self._image is None else self._image.copy()
        return None

    def close(self):
        self.physics.close()

    def _info(self, outcome: str | None, comparison: tuple[float, float, float] | None) -> dict:
        achieved = self.physics.achieved_pose()
        errors = (math.nan, math.nan) if self.cell is not None else \
            self.roll_error(achieved.gripper_roll_deg, self.object_roll_deg)
        return {
            "gripper_elevation_deg": achieved.gripper_elevation_deg,
            "gripper_roll_deg": achieved.gripper_roll_deg,
            "commanded_elevation_deg": self.elevation_deg,
            "commanded_roll_deg": self.roll_deg,
            "object_roll_deg": self.object_roll_deg,
            "roll_error_deg": errors[0],
            "roll_error_360_deg": errors[1],
            "off_axis_m": achieved.off_axis_m,
            "goal_rotation_deg": None if comparison is None else comparison[0],
            "goal_distance": None if comparison is None else comparison[1],
            "goal_coherence": None if comparison is None else comparison[2],
            "outcome": outcome,
            "steps": self.steps,
            **({} if self.servo is None else {
                "position_error_mm": math.nan if self.cell is not None else self.physics.grasp_offset_m() * 1000.0,
                "placement_offset_mm": self.physics.placement_offset_mm,
                "aim_mm": tuple(float(v) for v in self.servo.aim_mm),
                "fine_steps": self.servo.fine_steps, "aligned": self.servo.aligned}),
        }
