"""The camera between the rendered scene and the controller: what a real gripper camera adds.

MuJoCo renders a perfect image: no noise, no blur, no compression, a linear response and a
camera exactly on the gripper's axis. ``Camera`` turns that render into what a webcam-class
sensor delivers, each effect off (its neutral value) unless chosen, in the order light meets
them in a real camera:

| field | stands for | real camera |
| --- | --- | --- |
| ``vignetting`` | lens fall-off, ``1 - v r^2`` towards the image corner | every small lens darkens its corners 10-40% |
| ``defocus_px`` | Gaussian blur of sigma px | a fixed-focus lens off its focal distance (the gripper moves 10-30 cm) |
| ``motion_blur_px`` | a line blur this long, its direction random per image | the arm still moving during the exposure |
| ``exposure`` | multiplies the light reaching the sensor | auto-exposure settling, a different shutter |
| ``shot_noise_e`` | Poisson noise of a sensor whose full well is this many electrons | photon noise: a small pixel holds 1,000-10,000 e- |
| ``read_noise`` | Gaussian noise of sigma ``read_noise``/255 per channel | the sensor's read-out and amplifier noise, 2-10/255 in a webcam |
| ``white_balance`` | gains of red and blue against green | the camera's auto white balance drifting |
| ``gamma`` | the response curve, out = in ^ (1 / gamma) | sRGB encoding vs a linear or other tone curve |
| ``jpeg_quality`` | JPEG at this quality (1-100; 0: none) | an MJPEG stream (USB webcams at full frame rate) |

The camera mount (``mount_tilt_deg``, ``mount_offset_mm``) is a pose, not an image effect:
``KatanaPhysics.set_mount`` moves the camera in the gripper. ``Camera.sample`` draws a random
camera from ranges, for training under random cameras (``--camera-randomize``).
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from . import sensor

NEUTRAL = {"read_noise": 0.0, "shot_noise_e": 0.0, "defocus_px": 0.0, "motion_blur_px": 0.0,
           "jpeg_quality": 0, "gamma": 1.0, "exposure": 1.0, "white_balance": (1.0, 1.0),
           "vignetting": 0.0, "mount_tilt_deg": 0.0, "mount_offset_mm": 0.0}


class CameraSettings(BaseModel):
    """One camera: every image effect and the mount, each neutral by default."""
    model_config = ConfigDict(extra="forbid", frozen=True)
    read_noise: float = Field(0.0, ge=0, le=64, allow_inf_nan=False,
                              description="Gaussian read noise, sigma in 1/255 of full scale per channel")
    shot_noise_e: float = Field(0.0, ge=0, le=1e6, allow_inf_nan=False,
                                description="Poisson shot noise of a full well of this many electrons (0: none; "
                                "1000 is a small, noisy pixel)")
    defocus_px: float = Field(0.0, ge=0, le=10, allow_inf_nan=False, description="defocus blur, Gaussian sigma in px")
    motion_blur_px: float = Field(0.0, ge=0, le=30, allow_inf_nan=False,
                                  description="motion blur, length of the streak in px (direction random)")
    jpeg_quality: int = Field(0, ge=0, le=100, description="JPEG quality 1..100 (0: no compression)")
    gamma: float = Field(1.0, ge=0.2, le=5, allow_inf_nan=False,
                         description="tone curve: out = in ^ (1/gamma) (1: as rendered)")
    exposure: float = Field(1.0, ge=0.1, le=4, allow_inf_nan=False, description="exposure multiplier")
    white_balance: tuple[float, float] = Field((1.0, 1.0), description="red and blue gains against green, "
                                               "each 0.5..2")
    vignetting: float = Field(0.0, ge=0, le=0.9, allow_inf_nan=False,
                              description="brightness lost at the image corner (1 - v r^2)")
    mount_tilt_deg: float = Field(0.0, ge=0, le=10, allow_inf_nan=False,
                                  description="camera tilted off the gripper's axis, deg")
    mount_offset_mm: float = Field(0.0, ge=0, le=20, allow_inf_nan=False,
                                   description="camera shifted off the gripper's axis, mm")

    @field_validator("white_balance")
    @classmethod
    def _gains(cls, value: tuple[float, float]) -> tuple[float, float]:
        if not all(math.isfinite(g) and 0.5 <= g <= 2.0 for g in value):
            raise ValueError("the red and blue gains must each lie in 0.5..2")
        return value

    @property
    def is_ideal(self) -> bool:
        return all(getattr(self, k) == v for k, v in NEUTRAL.items())

    def changed(self) -> dict:
        """The fields that differ from the ideal camera."""
        return {k: getattr(self, k) for k, v in NEUTRAL.items() if getattr(self, k) != v}


IDEAL = CameraSettings()


def _motion_kernel(length_px: float, angle_rad: float) -> np.ndarray:
    size = int(math.ceil(length_px)) | 1
    kernel = np.zeros((size, size), np.float32)
    c = size // 2
    dx, dy = math.cos(angle_rad), math.sin(angle_rad)
    for t in np.linspace(-length_px / 2, length_px / 2, max(2, int(length_px * 4))):
        x, y = int(round(c + t * dx)), int(round(c + t * dy))
        kernel[min(max(y, 0), size - 1), min(max(x, 0), size - 1)] = 1.0
    return kernel / kernel.sum()


@functools.lru_cache(maxsize=16)
def _vignette(height: int, width: int, strength: float) -> np.ndarray:
    """The lens fall-off ``1 - v r^2`` (r: 1 at the image's corner), float32 (h, w)."""
    return np.ascontiguousarray(1.0 - strength * _radius2(height, width))


@functools.lru_cache(maxsize=4)
def _radius2(height: int, width: int) -> np.ndarray:
    """r^2 of each pixel, 1 at the image's corner (float32 (h, w)): once per image size, each
    random camera's strength then one multiply."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    r2 = ((xx - (width - 1) / 2) ** 2 + (yy - (height - 1) / 2) ** 2) / (((width - 1) / 2) ** 2 + ((height - 1) / 2) ** 2)
    r2.flags.writeable = False
    return r2


_NO_ARRAY = np.zeros((1, 1), np.float32)
_NO_THRESHOLDS = (np.zeros(1), np.zeros(1, np.int64), np.zeros(1))


def apply(rgb: np.ndarray, settings: CameraSettings, rng: np.random.Generator) -> np.ndarray:
    """The image ``settings`` would deliver for the rendered ``rgb`` (uint8 RGB), with its noise
    drawn from ``rng``; the render itself when the camera is ideal. The lens (vignetting,
    defocus, motion blur) on a float image when it blurs, then the sensor's exposure, noise,
    white balance and tone curve in one compiled pass (``sensor.sensor``), and JPEG. A camera
    with no noise, no blur and no vignetting is a table per channel of the 256 levels,
    computed by that same pass."""
    s = settings
    if all(getattr(s, k) == NEUTRAL[k] for k in NEUTRAL if not k.startswith("mount")):
        return rgb
    h, w = rgb.shape[:2]
    if not (s.vignetting or s.defocus_px or s.motion_blur_px >= 1.0 or s.shot_noise_e or s.read_noise):
        out = cv2.LUT(np.ascontiguousarray(rgb), _levels(s))
    else:
        vignette = _vignette(h, w, float(s.vignetting)) if s.vignetting else _NO_ARRAY
        src, scale = rgb, np.float32(1.0 / 255.0)
        if s.defocus_px or s.motion_blur_px >= 1.0:      # the lens blurs the light before it meets the sensor
            src, scale = rgb.astype(np.float32) / 255.0, np.float32(1.0)
            if s.vignetting:
                src *= vignette[..., None]
                vignette = _NO_ARRAY
            if s.defocus_px:
                src = cv2.GaussianBlur(src, (0, 0), s.defocus_px, borderType=cv2.BORDER_REFLECT)
            if s.motion_blur_px >= 1.0:
                src = cv2.filter2D(src, -1, _motion_kernel(s.motion_blur_px, rng.uniform(0, math.pi)),
                                   borderType=cv2.BORDER_REFLECT)
        if vignette is not _NO_ARRAY:
            vignette = np.repeat(vignette, 3, axis=1)
        # Poisson shot noise as its Gaussian limit (exact enough past ~20 e-), with the read noise
        seed = int(rng.integers(2**63)) if (s.shot_noise_e or s.read_noise) else 0
        out = _sense(np.ascontiguousarray(src).reshape(h, 3 * w), scale, vignette, s, seed).reshape(h, w, 3)
    if s.jpeg_quality:
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(out, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(s.jpeg_quality)])
        out = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return out


def _sense(src: np.ndarray, scale, vignette: np.ndarray, s: CameraSettings, seed: int) -> np.ndarray:
    gains = np.tile(np.array([s.white_balance[0], 1.0, s.white_balance[1]], np.float32), src.shape[1] // 3)
    curved = s.gamma != 1.0
    tone = sensor.tone_thresholds(float(s.gamma)) if curved else _NO_THRESHOLDS
    return sensor.sensor(src, scale, vignette, float(s.exposure), float(s.shot_noise_e), float(s.read_noise / 255.0),
                         seed, gains, curved, tone, np.empty(src.shape, np.uint8))


@functools.lru_cache(maxsize=64)
def _levels(s: CameraSettings) -> np.ndarray:
    """What a noise-free, blur-free camera makes of each channel's 256 levels: (256, 1, 3) uint8."""
    levels = np.repeat(np.arange(256, dtype=np.uint8), 3).reshape(256, 3)
    return _sense(levels, np.float32(1.0 / 255.0), _NO_ARRAY, s, 0).reshape(256, 1, 3)


# -- the command line: the same flags on train, actor, eval and render ---------------------
_PAIR_FIELDS = {"white_balance": ("R,B", "--white-balance")}


def _pair(flag: str):
    def parse(text: str) -> tuple[float, float]:
        try:
            a, b = (float(v) for v in str(text).split(","))
        except ValueError:
            import argparse
            raise argparse.ArgumentTypeError(f"must be two numbers A,B, got {text!r}") from None
        return (a, b)
    return parse


def add_arguments(parser) -> None:
    """``--read-noise``, ``--jpeg-quality``, ... (every ``CameraSettings`` field) and
    ``--placement-offset-mm X,Y``."""
    from services.config import add_field_flag

    group = parser.add_argument_group("camera and placement (each off unless given; camera.py)")
    for name, info in CameraSettings.model_fields.items():
        if name in _PAIR_FIELDS:
            metavar, flag = _PAIR_FIELDS[name]
            group.add_argument(flag, dest=name, type=_pair(flag), default=info.default, metavar=metavar,
                               help=f"{info.description} (default {','.join(f'{v:g}' for v in info.default)})")
        else:
            add_field_flag(group, CameraSettings, name)
    group.add_argument("--placement-offset-mm", type=_pair("--placement-offset-mm"), default=(0.0, 0.0),
                       metavar="X,Y", help="the pack (and the turntable's centre) this far off its nominal "
                       "place on the table, mm (default 0,0; at most 100 mm)")


def from_args(args) -> tuple[CameraSettings, tuple[float, float]]:
    """The camera and the placement the flags ask for; ``UsageError`` in one sentence."""
    from pydantic import ValidationError

    from services.errors import from_validation

    try:
        camera = CameraSettings(**{name: getattr(args, name) for name in CameraSettings.model_fields})
    except ValidationError as exc:
        raise from_validation(exc) from None
    return camera, check_placement(args.placement_offset_mm)


def check_placement(offset_mm) -> tuple[float, float]:
    from services.errors import UsageError

    try:
        dx, dy = (float(v) for v in offset_mm)
    except (TypeError, ValueError):
        raise UsageError(f"--placement-offset-mm must be X,Y in mm, got {offset_mm!r}") from None
    if not (math.isfinite(dx) and math.isfinite(dy) and math.hypot(dx, dy) <= 100.0):
        raise UsageError(f"--placement-offset-mm must be X,Y in mm within 100 mm of the nominal place, "
                         f"got {dx:g},{dy:g}")
    return (dx, dy)


def describe(camera: CameraSettings, placement=(0.0, 0.0)) -> str:
    """What differs from the ideal cell, for a summary line ("ideal" when nothing does)."""
    parts = [f"{k} {','.join(f'{x:g}' for x in v) if isinstance(v, tuple) else format(v, 'g')}"
             for k, v in camera.changed().items()]
    if tuple(placement) != (0.0, 0.0):
        parts.append(f"placement {placement[0]:g},{placement[1]:g} mm")
    return ", ".join(parts) or "ideal"


class CameraRandomizer:
    """A random camera and placement each training episode (``--camera-randomize real``): each
    effect drawn independently, from none up to the levels a real cell reaches (``REAL``)."""

    REAL = {"read_noise": 10.0, "shot_noise_e": 1000.0, "defocus_px": 1.5, "motion_blur_px": 3.0,
            "jpeg_quality": 50, "gamma": (0.7, 1.4), "exposure": (0.8, 1.25), "white_balance": 1.15,
            "vignetting": 0.3, "mount_tilt_deg": 2.0, "mount_offset_mm": 3.0, "placement_mm": 20.0}
    PRESETS = ("real",)

    def __init__(self, levels: dict | None = None, p_each: float = 0.5):
        self.levels = dict(levels or self.REAL)
        self.p_each = p_each

    @classmethod
    def parse(cls, text: str) -> "CameraRandomizer":
        """``real``; ValueError otherwise."""
        if str(text).strip().lower() not in cls.PRESETS:
            raise ValueError(f"the camera randomisation must be one of {', '.join(cls.PRESETS)} or off, got {text!r}")
        return cls()

    def sample(self, rng: np.random.Generator) -> tuple[CameraSettings, tuple[float, float]]:
        """(camera, placement offset in mm): each effect present with probability ``p_each``."""
        lv, on = self.levels, lambda: rng.random() < self.p_each
        fields = {}
        if on():
            fields["read_noise"] = float(rng.uniform(0, lv["read_noise"]))
        if on():
            fields["shot_noise_e"] = float(lv["shot_noise_e"] * np.exp(rng.uniform(0, np.log(20))))
        if on():
            fields["defocus_px"] = float(rng.uniform(0, lv["defocus_px"]))
        if on():
            fields["motion_blur_px"] = float(rng.uniform(0, lv["motion_blur_px"]))
        if on():
            fields["jpeg_quality"] = int(rng.integers(lv["jpeg_quality"], 96))
        if on():
            fields["gamma"] = float(np.exp(rng.uniform(*np.log(lv["gamma"]))))
        if on():
            fields["exposure"] = float(np.exp(rng.uniform(*np.log(lv["exposure"]))))
        if on():
            g = np.log(lv["white_balance"])
            fields["white_balance"] = tuple(float(v) for v in np.exp(rng.uniform(-g, g, 2)))
        if on():
            fields["vignetting"] = float(rng.uniform(0, lv["vignetting"]))
        if on():
            fields["mount_tilt_deg"] = float(rng.uniform(0, lv["mount_tilt_deg"]))
            fields["mount_offset_mm"] = float(rng.uniform(0, lv["mount_offset_mm"]))
        placement = (0.0, 0.0)
        if on():
            r, a = lv["placement_mm"] * math.sqrt(rng.random()), rng.uniform(0, 2 * math.pi)
            placement = (float(r * math.cos(a)), float(r * math.sin(a)))
        return CameraSettings(**fields), placement


def to_flags(camera: CameraSettings, placement=(0.0, 0.0)) -> list[str]:
    """The flags that give an actor ``camera`` and ``placement`` (what train passes on)."""
    out = []
    for name, value in camera.changed().items():
        flag = _PAIR_FIELDS.get(name, (None, "--" + name.replace("_", "-")))[1]
        out += [flag, ",".join(f"{v:g}" for v in value) if isinstance(value, tuple) else f"{value:g}"]
    if tuple(placement) != (0.0, 0.0):
        out += ["--placement-offset-mm", f"{placement[0]:g},{placement[1]:g}"]
    return out
