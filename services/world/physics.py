"""Physics of the scene: the MuJoCo model, inverse and forward kinematics, joint noise, rendering.

This module knows the arm and the camera, not the task (dm_control's Physics/Task split): the
visual-servoing environment in ``env.py`` asks it to put the camera at a pose and to render.

Pose convention (paper Fig. 1): ``gripper_elevation_deg`` 0 puts the camera level with the
pack's centre looking horizontally, 90 puts it straight above looking down; the optical axis
always passes through the pack's centre at ``camera_distance_m``. ``gripper_roll_deg`` is the
camera's rotation about its optical axis, positive counter-clockwise seen from the camera's
side (so at elevation 90 it turns the same way as the object roll about the vertical).
Achieved angles are read back from MuJoCo's forward kinematics of the (noisy) joint angles.
"""

from __future__ import annotations

import contextlib
import ctypes.util
import functools
import hashlib
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.errors import UsageError

from .catalog import resolve
from .cell import NOMINAL_CENTRE_M, TURNTABLE_BOTTOM_Z, Arm, Layout, layout, placement_layout, planar_ik
from .light import DEFAULT_LIGHT, check_light
from .objects import SceneObject

SCENE_XML = Path(__file__).with_name("katana_scene.xml")   # its text is part of the scene's digest (every palette
                                                          # is keyed by it): its comments stay as first written
CAMERA = "gripper_cam"
JOINTS = ("pan", "lift1", "lift2", "lift3", "wrist_roll")
DEFAULT_CAMERA_DISTANCE_M = 0.20   # the milk pack's; other objects' follow from their size (cell.py)
IMAGE_SIZE = 200
SCENE_EXTENT_M = 7.2111  # MuJoCo's model extent (the floor's): the near plane is a fraction of it
ARM_GEOM_GROUP = 3  # not drawn by the gripper camera
GL_BACKENDS = ("egl", "osmesa", "glfw")


def _choose_gl_backend() -> None:
    """MUJOCO_GL is read once, at ``import mujoco``: default to EGL, fall back to OSMesa."""
    if "MUJOCO_GL" in os.environ:
        if os.environ["MUJOCO_GL"].lower() not in GL_BACKENDS:
            raise UsageError(f"MUJOCO_GL={os.environ['MUJOCO_GL']!r} is not a GL backend MuJoCo knows; "
                             f"set it to one of {', '.join(GL_BACKENDS)} (egl for headless machines)")
        return
    if ctypes.util.find_library("EGL") is None and ctypes.util.find_library("OSMesa"):
        os.environ["MUJOCO_GL"] = "osmesa"
    else:
        os.environ["MUJOCO_GL"] = "egl"
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


_choose_gl_backend()
import mujoco  # noqa: E402  (after the backend choice)


def _arm_from(model) -> Arm:
    body = model.body
    cam = model.camera(CAMERA).id
    shoulder_z = float(body("pedestal").pos[2] + body("pan_link").pos[2] + body("upper_arm").pos[2])
    return Arm(shoulder_z=shoulder_z, upper_arm_m=float(body("forearm").pos[0]),
               forearm_m=float(body("wrist").pos[0]),
               wrist_to_camera_m=float(body("gripper").pos[0] + model.cam_pos[cam][0]))


@functools.lru_cache(maxsize=1)
def arm() -> Arm:
    """The arm's pitch chain, read from the scene's XML (the same for every object)."""
    return _arm_from(mujoco.MjModel.from_xml_string(SCENE_XML.read_text(), assets=_assets(resolve(None), None)))


def cell_layout(obj: SceneObject, camera_distance_m: float | None = None) -> Layout:
    """Where ``obj`` stands and how far the camera looks from (``cell.py``); ObjectError when
    no place the arm reaches frames it."""
    return layout(obj, arm(), None if camera_distance_m is None else float(camera_distance_m))


def checked_object(spec=None, camera_distance_m: float | None = None) -> SceneObject:
    """``--object`` resolved and laid out in the cell: ObjectError (one sentence naming the
    file and the fix) for a folder that cannot be used or an object the arm cannot frame."""
    obj = resolve(spec)
    cell_layout(obj, camera_distance_m)
    return obj


_NOMINAL_XML = ('<body name="turntable" pos="0.31 0 -0.2525">', 'size="0.30 0.045"', 'pos="0 0 0.1425"',
                'znear="0.01"')
NEAR_PLANE_M = 0.01    # other objects than the pack: nearer than the pack's 7 cm (0.01 of the scene's extent)


def _scene_xml(obj: SceneObject, where: Layout | None) -> str:
    """The scene's XML with the turntable and the object where ``where`` puts them (the file as
    it is for the milk pack at its place)."""
    text = SCENE_XML.read_text()
    if where is None or (obj.digest == resolve(None).digest and (where.centre_x, where.centre_z) == NOMINAL_CENTRE_M
                         and round(where.turntable_top_z, 6) == -0.2075):
        return text
    half = (where.turntable_top_z - TURNTABLE_BOTTOM_Z) / 2
    body_z = TURNTABLE_BOTTOM_Z + half
    placed = (f'<body name="turntable" pos="{where.centre_x:.5f} 0 {body_z:.5f}">', f'size="0.30 {half:.5f}"',
              f'pos="0 0 {where.centre_z - body_z:.5f}"', f'znear="{NEAR_PLANE_M / SCENE_EXTENT_M:.6f}"')
    for old, new in zip(_NOMINAL_XML, placed):
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    return text


def _assets(obj: SceneObject, where: Layout | None) -> dict[str, bytes]:
    return {"katana_scene.xml": _scene_xml(obj, where).encode(), "pack.obj": obj.mesh.encode(), "pack_atlas.png": obj.texture}


@functools.lru_cache(maxsize=16)
def scene_assets(obj: SceneObject | None = None, where: Layout | None = None) -> dict[str, bytes]:
    """The scene's XML and generated files for an object where it stands, by name (what
    ``MjModel`` is compiled from). Default: the milk pack at its place."""
    obj = resolve(obj)
    return _assets(obj, cell_layout(obj) if where is None else where)


def scene_digest(obj: SceneObject | None = None, where: Layout | None = None) -> str:
    """Content hash of everything that decides what the camera sees."""
    h = hashlib.sha256()
    for name, blob in sorted(scene_assets(obj, where).items()):
        h.update(name.encode())
        h.update(blob)
    return h.hexdigest()[:16]


def load_model(obj: SceneObject | None = None, where: Layout | None = None) -> "mujoco.MjModel":
    assets = scene_assets(obj, where)
    return mujoco.MjModel.from_xml_string(assets["katana_scene.xml"].decode(), assets=assets)


@dataclass(frozen=True)
class AchievedPose:
    """Truth from forward kinematics of the joint angles actually applied."""
    gripper_elevation_deg: float
    gripper_roll_deg: float   # wrapped to [0, 360)
    off_axis_m: float         # distance of the pack's centre from the optical axis
    camera_distance_m: float  # distance of the camera from the pack's centre


class KatanaPhysics:
    """The arm, its camera and the pack on the turntable, in one MuJoCo model.

    >>> physics = KatanaPhysics()
    >>> q = physics.inverse_kinematics(45.0, 30.0)
    >>> physics.set_joints(q); physics.set_object_roll(30.0)
    >>> rgb = physics.render()          # (200, 200, 3) uint8
    """

    def __init__(self, camera_distance_m: float | None = None, image_size: int = IMAGE_SIZE,
                 object=None, anywhere: bool = False):
        self.object = resolve(object)
        # anywhere: the cell where the object may stand within the layout's placement radius of
        # its place, and the arm aims wherever it is (cell.placement_layout)
        self.layout = placement_layout(self.object, arm()) if anywhere else cell_layout(self.object, camera_distance_m)
        self.anywhere = bool(anywhere)
        self.model = load_model(self.object, self.layout)
        self.data = mujoco.MjData(self.model)
        self.image_size = int(image_size)
        self._joint_qpos = np.array([self.model.joint(j).qposadr[0] for j in JOINTS])
        self._roll_qpos = self.model.joint("object_roll").qposadr[0]
        self._cam_id = self.model.camera(CAMERA).id
        self._forward()
        # geometry, read from the model so the XML is the one place it is written
        self.arm = _arm_from(self.model)
        self.shoulder = self.data.body("upper_arm").xpos.copy()
        self._turntable_id = self.model.body("turntable").id
        # the object's centre (its bounding box's) above the turntable's origin: MuJoCo places a
        # mesh geom at the mesh's centre of mass, which a user's mesh need not share
        self._centre_above = np.array([0.0, 0.0, self.layout.centre_z - self.model.body_pos[self._turntable_id][2]])
        self.pack_centre = self.object_centre()      # nominal: where the IK aims
        self._gripper_id = self.model.body("gripper").id
        self._turntable_nominal = self.model.body_pos[self._turntable_id].copy()
        self._cam_nominal = (self.model.cam_pos[self._cam_id].copy(), self.model.cam_quat[self._cam_id].copy())
        self._cam_rot_nominal = np.zeros(9)
        mujoco.mju_quat2Mat(self._cam_rot_nominal, self._cam_nominal[1])
        self.placement_offset_mm = (0.0, 0.0)
        self.mount = (0.0, 0.0)        # (tilt deg, offset mm) of the camera in the gripper
        self.camera_distance_m = self.layout.camera_distance_m
        self.pan_nominal_rad = math.atan2(self.pack_centre[1] - self.shoulder[1],
                                          self.pack_centre[0] - self.shoulder[0])
        self.top_z = float(self.pack_centre[2] + self.object.half_height_m)   # the object's top, at its place
        self._object_geom = self.model.geom("pack").id
        self._renderer = None
        self._base_light = (self.model.light_diffuse.copy(), self.model.light_ambient.copy())
        self.light = DEFAULT_LIGHT
        self._scene_option = mujoco.MjvOption()
        self._scene_option.geomgroup[ARM_GEOM_GROUP] = 0
        self._scene_option.sitegroup[ARM_GEOM_GROUP] = 0
        for elevation in (0.0, 45.0, 90.0):  # fail at start-up, not mid-episode
            self.inverse_kinematics(elevation, 0.0)

    # -- kinematics ---------------------------------------------------------------------
    def inverse_kinematics(self, gripper_elevation_deg: float, gripper_roll_deg: float,
                           aim_mm=(0.0, 0.0)) -> np.ndarray:
        """Joint angles (rad; pan, lift1..3, wrist_roll) putting the camera at the pose, looking
        at the point ``aim_mm`` (x, y on the table, mm) from the object's place, at its centre's
        height.

        Analytic: the pan faces the point; the pitch chain is a planar 2-link problem for the
        wrist-pitch joint, whose gripper must point along the optical axis (the three lift
        angles sum to the elevation); the wrist roll is the gripper roll, less the part of the
        pan's turn that turns the camera about its own axis (its sine of the elevation: all of
        it from straight above), so a gripper roll turns the view alike wherever the arm aims.
        Elbow up.
        """
        ax, ay = (float(v) / 1000.0 for v in aim_mm)
        x, y = self.pack_centre[0] + ax - self.shoulder[0], self.pack_centre[1] + ay - self.shoulder[1]
        shoulder, elbow, wrist, _ = planar_ik(self.arm, math.hypot(x, y), self.pack_centre[2], self.camera_distance_m,
                                              gripper_elevation_deg)
        if shoulder is None:
            raise ValueError(f"pose elevation {gripper_elevation_deg:g} deg at camera distance "
                             f"{self.camera_distance_m:g} m, aiming {math.hypot(ax, ay) * 1000:.1f} mm off the "
                             f"object's place, is out of the arm's reach")
        pan = math.atan2(y, x)
        roll = math.radians(gripper_roll_deg) - (pan - self.pan_nominal_rad) * math.sin(math.radians(gripper_elevation_deg))
        return np.array([pan, shoulder, elbow, wrist, roll], dtype=np.float64)

    def joints(self) -> np.ndarray:
        """The joint angles (rad) as they stand: pan, lift1..3, wrist_roll."""
        return self.data.qpos[self._joint_qpos].copy()

    def move_to(self, gripper_elevation_deg: float, gripper_roll_deg: float, joint_noise_deg: float = 0.0,
                rng: np.random.Generator | None = None, aim_mm=(0.0, 0.0)) -> np.ndarray:
        """Command a pose (looking at ``aim_mm``): its joint angles, each with Gaussian noise of
        sigma ``joint_noise_deg`` (drawn from ``rng``), applied; returns the joint angles set (rad)."""
        joints = self.inverse_kinematics(gripper_elevation_deg, gripper_roll_deg, aim_mm)
        if joint_noise_deg > 0:
            joints = joints + rng.normal(0.0, math.radians(joint_noise_deg), joints.shape)
        self.set_joints(joints)
        return joints

    def set_joints(self, joints_rad: np.ndarray) -> None:
        self.data.qpos[self._joint_qpos] = joints_rad
        self._forward()

    def set_object_roll(self, object_roll_deg: float) -> None:
        self.data.qpos[self._roll_qpos] = math.radians(object_roll_deg)
        self._forward()

    def _forward(self) -> None:
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)  # camera poses are not part of mj_kinematics

    @contextlib.contextmanager
    def nominal_cell(self, scene_light: bool = False):
        """The cell as designed for a moment: the camera on its mount, the object at its place
        (``scene_light``: under the scene's own light too); afterwards the arm, the object's
        roll, the mount, the placement and the light are back as they were."""
        joints, roll = self.joints(), float(self.data.qpos[self._roll_qpos])
        light, mount, placement = self.light, self.mount, self.placement_offset_mm
        self.set_mount(0.0, 0.0)
        self.set_placement((0.0, 0.0))
        if scene_light:
            self.set_light(DEFAULT_LIGHT)
        try:
            yield self
        finally:
            self.set_light(light)
            self.set_mount(*mount)
            self.set_placement(placement)
            self.data.qpos[self._roll_qpos] = roll
            self.set_joints(joints)

    @contextlib.contextmanager
    def recording_cell(self):
        """The object at its place for a moment, the camera on the mount it has (a cell records
        its goal image with its own camera); afterwards the arm, the object's roll and the
        placement are back as they were."""
        joints, roll, placement = self.joints(), float(self.data.qpos[self._roll_qpos]), self.placement_offset_mm
        self.set_placement((0.0, 0.0))
        try:
            yield self
        finally:
            self.set_placement(placement)
            self.data.qpos[self._roll_qpos] = roll
            self.set_joints(joints)

    # -- the cell as it really stands --------------------------------------------------
    def set_placement(self, offset_mm=(0.0, 0.0)) -> None:
        """Put the pack (and the turntable's centre with it) ``offset_mm`` (x, y on the table, mm)
        off its nominal place; the arm aims where it is told (``aim_mm``), not at the object."""
        dx, dy = (float(v) for v in offset_mm)
        if not (math.isfinite(dx) and math.isfinite(dy) and math.hypot(dx, dy) <= 100.0):
            raise ValueError(f"the placement offset must be x,y in mm within 100 mm, got {offset_mm}")
        self.model.body_pos[self._turntable_id] = self._turntable_nominal + np.array([dx, dy, 0.0]) / 1000.0
        self.placement_offset_mm = (dx, dy)
        self._forward()

    def set_mount(self, tilt_deg: float = 0.0, offset_mm: float = 0.0) -> None:
        """Mount the camera ``tilt_deg`` off the gripper's axis (turned about the image's
        horizontal axis) and ``offset_mm`` beside it (along the image's vertical axis)."""
        if not (math.isfinite(tilt_deg) and math.isfinite(offset_mm) and abs(tilt_deg) <= 10
                and abs(offset_mm) <= 20):
            raise ValueError(f"the camera mount must be tilted at most 10 deg and offset at most 20 mm, "
                             f"got {tilt_deg} deg, {offset_mm} mm")
        pos, quat = self._cam_nominal
        half = math.radians(tilt_deg) / 2
        turn = np.array([math.cos(half), math.sin(half), 0.0, 0.0])     # about the camera's own x
        new_quat = np.zeros(4)
        mujoco.mju_mulQuat(new_quat, quat, turn)
        self.model.cam_quat[self._cam_id] = new_quat
        self.model.cam_pos[self._cam_id] = pos + self._cam_rot_nominal.reshape(3, 3)[:, 1] * offset_mm / 1000.0
        self.mount = (float(tilt_deg), float(offset_mm))
        self._forward()

    def object_centre(self) -> np.ndarray:
        """Where the object's centre stands now (the turntable moved by a placement offset)."""
        return self.data.xpos[self._turntable_id] + self._centre_above

    def camera_frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Where the gripper's camera looks from, by forward kinematics of the joints as the arm
        reads them (its own encoders; no object in it): (position, image right, image up,
        forward), world frame. The camera's mount in the gripper is not in it: the arm knows its
        own joints, not how its camera was screwed on."""
        body_pos, body_rot = self.data.xpos[self._gripper_id], self.data.xmat[self._gripper_id].reshape(3, 3)
        xmat = body_rot @ self._cam_rot_nominal.reshape(3, 3)
        return body_pos + body_rot @ self._cam_nominal[0], xmat[:, 0], xmat[:, 1], -xmat[:, 2]

    def grasp_offset_m(self) -> float:
        """Truth, for the evaluation: how far the gripper's axis passes from the object's grasp
        centre (the middle of its top, where a grasp from above closes), in the table plane at
        that height: where the object really stands."""
        pos, _, _, forward = self.camera_frame()
        top = self.object_centre() + np.array([0.0, 0.0, self.object.half_height_m])
        if abs(forward[2]) < 1e-6:
            return float("inf")
        hit = pos + (top[2] - pos[2]) / forward[2] * forward
        return float(math.hypot(hit[0] - top[0], hit[1] - top[1]))

    def render_empty(self) -> np.ndarray:
        """The view as it stands with the object taken away: what a cell records of its empty
        turntable to tell the object from its background."""
        rgba = self.model.geom_rgba[self._object_geom].copy()
        self.model.geom_rgba[self._object_geom] = (0.0, 0.0, 0.0, 0.0)
        try:
            return self.render()
        finally:
            self.model.geom_rgba[self._object_geom] = rgba

    def achieved_pose(self) -> AchievedPose:
        """Forward kinematics: elevation, roll and off-axis error of the gripper's nominal camera
        frame as it stands (the gripper's pose; a mount error does not change it), against the
        pack where it really stands."""
        body_pos, body_rot = self.data.xpos[self._gripper_id], self.data.xmat[self._gripper_id].reshape(3, 3)
        pos = body_pos + body_rot @ self._cam_nominal[0]
        xmat = body_rot @ self._cam_rot_nominal.reshape(3, 3)  # columns: camera x, y, z in world
        (x0, _, b0), (x1, _, b1), (x2, _, b2) = xmat.tolist()
        # back (the camera's z): from the pack towards the camera; cam_x: the image's x axis
        elevation = math.degrees(math.atan2(b2, math.hypot(b0, b1)))
        r0, r1 = math.sin(self.pan_nominal_rad), -math.cos(self.pan_nominal_rad)
        along_ref = r0 * b0 + r1 * b1
        r0, r1, r2 = r0 - along_ref * b0, r1 - along_ref * b1, -along_ref * b2
        norm = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
        r0, r1, r2 = r0 / norm, r1 / norm, r2 / norm
        cross = ((r1 * x2 - r2 * x1) * b0 + (r2 * x0 - r0 * x2) * b1 + (r0 * x1 - r1 * x0) * b2)
        roll = math.degrees(math.atan2(cross, r0 * x0 + r1 * x1 + r2 * x2)) % 360.0
        t0, t1, t2 = (self.object_centre() - pos).tolist()
        along = -(t0 * b0 + t1 * b1 + t2 * b2)
        off_axis = math.sqrt((t0 + along * b0) ** 2 + (t1 + along * b1) ** 2 + (t2 + along * b2) ** 2)
        return AchievedPose(elevation, roll, off_axis, math.sqrt(t0 * t0 + t1 * t1 + t2 * t2))

    # -- rendering ----------------------------------------------------------------------
    def set_light(self, light=DEFAULT_LIGHT) -> None:
        """Multiply the scene light's diffuse and ambient colour by (R, G, B) (1,1,1: as built)."""
        self.light = check_light(light)
        diffuse, ambient = self._base_light
        self.model.light_diffuse[:] = diffuse * np.array(self.light)
        self.model.light_ambient[:] = ambient * np.array(self.light)

    def light_headroom(self) -> float:
        """The light term (ambient + diffuse * cos) of an upward-facing surface, the brightest in
        this scene, under the default light: MuJoCo clamps each channel's at 1."""
        diffuse, ambient = self._base_light
        direction = -np.asarray(self.model.light_dir[0], float)
        cos_up = max(0.0, direction[2] / np.linalg.norm(direction))
        return float(min(1.0, (ambient[0] + diffuse[0] * cos_up).max()))

    def render(self) -> np.ndarray:
        """The gripper camera's image, (size, size, 3) uint8 RGB."""
        if self._renderer is None:
            self._renderer = _make_renderer(self.model, self.image_size)
        renderer = self._renderer
        renderer.update_scene(self.data, camera=CAMERA, scene_option=self._scene_option)
        flags = renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0
        return renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def _make_renderer(model, size: int):
    backend = os.environ.get("MUJOCO_GL", "")
    try:
        return mujoco.Renderer(model, height=size, width=size)
    except Exception as exc:  # noqa: BLE001 - every GL failure gets the same advice
        raise UsageError(
            f"could not create an offscreen GL context with MUJOCO_GL={backend!r} ({exc}); "
            "install the Mesa EGL/OSMesa libraries (bash scripts/setup.sh does) or set "
            "MUJOCO_GL=osmesa, and create the renderer inside each worker process "
            "(multiprocessing start method 'spawn')") from None
