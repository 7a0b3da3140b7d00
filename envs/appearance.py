"""Appearance randomization: the ways one bronchoscope video differs from another, seeded and switchable.

A localizer that works on the simulator's clean frames must also work on real scopes, whose images differ
in light, optics, sensor and the state of the mucosa. :class:`AppearanceConfig` picks a level (``none``,
``mild``, ``strong``, ``realistic``) and switches each factor on or off; :class:`Appearance` applies it. Some
factors change the MuJoCo model once per episode (at ``reset``), the others post-process every rendered frame:

| factor       | when      | what changes                                                                  |
|--------------|-----------|-------------------------------------------------------------------------------|
| light        | episode   | tip light intensity (``light_diffuse``), inverse-square falloff (``light_attenuation``) |
| mucosa       | episode   | mucosa colour (material ``rgba`` tint), a new texture (new texture seed) and its contrast |
| specular     | frame     | per-pixel specular highlights of the wet wall, of a drawn strength and shininess |
| mucus        | episode   | darker wet patches in the textures; clusters of small bubbles (spheres, sharp highlight) |
| blur         | frame     | motion blur from the scope's actual motion during the exposure                |
| distortion   | episode + frame | barrel lens distortion                                                  |
| vignetting   | episode + frame | lens falloff towards the image circle's edge                             |
| exposure     | frame     | auto-exposure: a gain servo that holds the mean brightness, as real scopes do  |
| noise        | frame     | shot noise (variance proportional to signal) plus read noise, both times the gain |
| mask         | episode + frame | the scope's black round or octagonal image mask                          |

Level ``realistic`` makes frames whose statistics match real ones (``benchmarks.realism`` measures how
well a classifier tells them apart): broader ranges of the factors above (broad specular lobes, paler
and yellower mucosa with fewer vessels outside the trachea, more bubbles, mask shapes of MASK_SHAPES in
black or dark grey) and six factors only it has:

| factor       | when      | what changes                                                                  |
|--------------|-----------|-------------------------------------------------------------------------------|
| colour       | frame     | glare, sensor clip; sharpening, white balance, saturation, tone, contrast, black level |
| instrument   | episode + frame | a forceps or needle sheath entering from one side, fixed in the image    |
| strands      | episode + frame | out-of-focus mucus strands on the lens                                   |
| compression  | frame     | JPEG artefacts of recorded or streamed video                                   |
| overlay      | frame     | text, a running timestamp, icons, a scale bar, sometimes a coloured frame        |
| resolution   | frame     | a sensor of fewer pixels than the frame, scaled up by the processor (softer detail) |

The processor's saturation spares near-neutral pixels and pixels with two channels clipped, so white
sheaths and glints stay white (with the white balance's faint tint) while the wall turns red.

Frame processing follows the light path: highlights (scene), blur (during the exposure), instrument and
strands (in front of the lens), distortion and vignetting (optics), exposure gain, colour and noise
(sensor and processor), resolution, quantization, mask, overlay and compression (video processor). The old levels
never draw or apply what only ``realistic`` has, so ``none``, ``mild`` and ``strong`` frames and draws are
as they are without it.

Why highlights are added per frame rather than by raising the materials' ``specular``: MuJoCo's classic
renderer lights per vertex, and on the decimated wall (a vertex every ~2 mm) its specular term is
interpolated away; raising it changes frames by a grey level or two. Real wet mucosa shows glints wherever
it faces the scope. With the light beside the camera, Blinn-Phong's half vector is the view direction, so
a glint is ``strength * L_spec * (n.v)^(128 shininess) * falloff(d) * spot``: ``d`` per pixel from a depth
render, ``n`` the lumen field's smooth normal (``anatomy.field``, so cartilage-ring relief shines too) at
the surface points of a 32 x 32 grid of pixels. In a straight tube seen along its axis no wall faces the
scope, so there are glints only on carinas, ring ridges, bends and walls the tip turns to. The depth comes from
the frame's own render (its depth buffer), so glints cost no second render.

``none`` changes nothing: the environment's frames stay byte-identical and no random number is drawn.

Determinism: everything is drawn from one generator per episode, seeded from the environment's episode
RNG (so from ``reset(seed=)``) and :attr:`AppearanceConfig.seed`. The appearance draw comes after every
other reset draw, so the motion of an episode does not depend on its appearance, and ``seed`` alone
varies the looks of one fixed motion. The numbers of each level are in :data:`LEVELS` with their reasons.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import cv2
import mujoco
import numpy as np

from envs.anatomy.texture import mucosa_texture
from envs.camera import HIDDEN_GROUP, SHOWN_GROUP, FrameGeometry, TipCamera
from envs.scene import RING_COUNT, TEXTURE_SIZE

if TYPE_CHECKING:
    from envs.anatomy.model import Anatomy
    from envs.breathing import Breathing

FACTORS = ("light", "mucosa", "specular", "mucus", "blur", "distortion", "vignetting", "exposure", "noise", "mask")
# Only level realistic has these.
REALISTIC_FACTORS = ("colour", "instrument", "strands", "compression", "overlay", "resolution")
ALL_FACTORS = FACTORS + REALISTIC_FACTORS
LEVEL_NAMES = ("none", "mild", "strong", "realistic")
MASK_SHAPES = ("crop", "round", "octagon", "cut_rect", "letterbox")  # the shapes level realistic draws
TEXTURES = {"mucosa": 0, "mucosa_ringed": RING_COUNT}  # texture name -> cartilage rings (as envs.scene builds them)
LIGHT = "tip_light"  # the light envs.scene mounts on the tip
GLINT_GRID = 32  # wall normals are looked up on this many rows and columns and interpolated (they vary smoothly)
BUBBLE_CULL = 0.04  # bubbles farther than this (m) are not drawn: at 40 mm a 0.3 mm bubble is under 2 px
PALE_MUCOSA = np.array([232.0, 198.0, 168.0], np.float32)  # pale yellowish mucosa (realistic's ``pale`` blend)
OVERLAY_COLOURS = ((255, 255, 255), (230, 230, 230), (255, 240, 120), (140, 255, 140), (120, 200, 255))


@dataclass(frozen=True)
class LevelParams:
    """The ranges one level draws from (uniform unless stated); the reasons are the field comments."""

    # Tip light: LED drive and fibre bundles differ between scopes and age; the falloff coefficient
    # (log-uniform) changes how fast the wall darkens with distance. Auto-exposure then compensates part.
    light_gain: tuple[float, float]
    falloff_gain: tuple[float, float]
    # Mucosa: pale pink to inflamed red; each channel of the material tint is scaled within [1 - tint, 1]
    # and the texture contrast around its mean by ``texture_contrast``.
    tint: float
    texture_contrast: tuple[float, float]
    # Wetness: highlight strength (1 = the light's full specular colour on a wall facing the camera) and
    # shininess (MuJoCo's units: exponent 128 * shininess; the scene's materials use 0.55-0.6).
    highlight: tuple[float, float]
    shininess: tuple[float, float]
    # Mucus: darker wet patches per texture (count, peak darkening, radius in texture pixels; one pixel of
    # the 512 texture is about 0.1 mm of tracheal wall), bubble clusters over the whole airway, bubbles per
    # cluster and bubble radius (m; bubbles in airway mucus are a tenth to half a millimetre across).
    patches: int
    patch_depth: tuple[float, float]
    patch_radius: tuple[float, float]
    bubble_clusters: int
    bubbles_per_cluster: tuple[int, int]
    bubble_radius: tuple[float, float]
    # Motion blur: exposure time as a fraction of the 1/30 s frame interval (dim airways need long
    # exposures; 1.0 is a shutter open for the whole frame).
    exposure_fraction: tuple[float, float]
    # Barrel distortion coefficient k (r_u = r_d (1 + k r_d^2) / (1 + k), r = 1 at the frame edge): wide-angle
    # endoscope optics bend straight lines visibly; k = 0.25 magnifies the centre by 1.25.
    distortion: tuple[float, float]
    # Vignetting: brightness at the frame's edge (r = 1, mid-side) relative to its centre, cos^4-like.
    vignetting_edge: tuple[float, float]
    # Auto-exposure: the mean grey level (0-255, inside the mask; nominal frames average 80-110) it holds,
    # the gain limits, and the fraction of the remaining error corrected per frame (0.3: 90 % in 7 frames,
    # about 0.2 s, as fast as scope video processors settle).
    exposure_target: tuple[float, float]
    exposure_gain: tuple[float, float]
    exposure_rate: float
    # Sensor noise, grey levels: shot noise variance = shot * gain * signal, read noise std = read * gain.
    # shot 0.05 is 2.5 levels at mid grey and unit gain, 0.15 is 4.4: the few grey levels of noise of the
    # 1-2 um pixels of chip-on-tip endoscope sensors; at the top exposure gain it doubles, as dim video does.
    shot: tuple[float, float]
    read: tuple[float, float]
    # Image mask: diameter of the round field of view relative to the frame width (above 1 only the
    # corners are black), probability of an octagonal mask instead, and its corner cut (fraction of side).
    mask_diameter: tuple[float, float]
    octagon: float
    octagon_cut: tuple[float, float]


LEVELS: dict[str, LevelParams] = {
    "mild": LevelParams(
        light_gain=(0.85, 1.15),
        falloff_gain=(0.8, 1.25),
        tint=0.06,
        texture_contrast=(0.9, 1.1),
        highlight=(0.2, 0.6),
        shininess=(0.3, 0.6),
        patches=3,
        patch_depth=(0.15, 0.3),
        patch_radius=(10.0, 25.0),
        bubble_clusters=4,
        bubbles_per_cluster=(1, 4),
        bubble_radius=(0.0001, 0.0003),
        exposure_fraction=(0.3, 0.6),
        distortion=(0.03, 0.1),
        vignetting_edge=(0.75, 0.9),
        exposure_target=(75.0, 100.0),
        exposure_gain=(0.6, 1.8),
        exposure_rate=0.3,
        shot=(0.02, 0.05),
        read=(0.5, 1.5),
        mask_diameter=(1.05, 1.2),
        octagon=0.0,
        octagon_cut=(0.15, 0.15),
    ),
    "strong": LevelParams(
        light_gain=(0.65, 1.4),
        falloff_gain=(0.6, 1.7),
        tint=0.15,
        texture_contrast=(0.7, 1.3),
        highlight=(0.1, 1.2),
        shininess=(0.15, 0.8),
        patches=8,
        patch_depth=(0.2, 0.45),
        patch_radius=(12.0, 40.0),
        bubble_clusters=12,
        bubbles_per_cluster=(2, 6),
        bubble_radius=(0.0001, 0.00045),
        exposure_fraction=(0.6, 1.0),
        distortion=(0.1, 0.25),
        vignetting_edge=(0.55, 0.8),
        exposure_target=(60.0, 120.0),
        exposure_gain=(0.4, 3.0),
        exposure_rate=0.3,
        shot=(0.05, 0.15),
        read=(1.0, 3.0),
        mask_diameter=(0.95, 1.15),
        octagon=0.5,
        octagon_cut=(0.12, 0.22),
    ),
}


# Level realistic: its ranges are chosen against the statistics of the nine real frames shipped in
# ../shared/data/real_frames (hue-saturation and brightness histograms, gradient statistics, valid-region share;
# ``benchmarks.realism``: the classifier's weights and each real frame's nearest simulated frame) and against
# the frames themselves: in-vivo video (saturated red, bright, round mask, a white instrument, blood) and
# phantom / in-vivo crops (pale pink, mauve or beige, no mask, soft). No other real frames are used; the
# ranges are kept wider than those nine frames span, so that other scopes fall inside them. Its extra
# factors are in REALISTIC.
LEVELS["realistic"] = LevelParams(
    light_gain=(0.6, 1.5),
    falloff_gain=(0.5, 2.0),
    tint=0.12,
    texture_contrast=(0.5, 1.1),
    highlight=(0.3, 1.5),
    shininess=(0.02, 0.25),  # broad lobes: the wide sheen of a mucus film, besides the sharp glints
    patches=8,
    patch_depth=(0.15, 0.4),
    patch_radius=(12.0, 40.0),
    bubble_clusters=16,
    bubbles_per_cluster=(2, 8),
    bubble_radius=(0.0001, 0.0006),
    exposure_fraction=(0.3, 1.0),
    distortion=(0.05, 0.25),
    vignetting_edge=(0.5, 0.9),
    exposure_target=(60.0, 160.0),  # the real frames' mean brightness inside the mask spans 100-235
    exposure_gain=(0.4, 4.0),
    exposure_rate=0.3,
    shot=(0.03, 0.15),
    read=(0.5, 3.0),
    mask_diameter=(0.7, 1.0),  # round masks: valid share 0.38-0.79 (the in-vivo videos show 0.49)
    octagon=0.0,  # unused: REALISTIC.mask_shapes picks the shape
    octagon_cut=(0.12, 0.25),
)


@dataclass(frozen=True)
class Profile:
    """A kind of scope video: the draws of level ``realistic`` that go together in real frames.

    Real frames come as processor video (a mask, strongly saturated red-orange, bright to over-exposed,
    sharpened, often a white instrument) or as cropped frames (no mask, pale pink, mauve or beige, soft,
    flat contrast, lifted and cool shadows); saturated magenta, the middle ground of independent draws, is
    in neither.
    """

    weight: float
    mask_shapes: tuple[float, ...]  # probability of each shape of MASK_SHAPES ("crop": no mask, a cropped frame)
    saturation: tuple[float, float]  # log-uniform gain of HSV's S at constant V
    gamma: tuple[float, float]  # tone curve; below 1 brightens the mid-tones
    brightness: tuple[float, float]  # the processor's output gain after the auto-exposure
    blue: tuple[float, float]  # blue's white-balance gain relative to green's (above 1: pinker, mauve)
    sharpen: tuple[float, float]  # edge enhancement: unsharp-mask amount, sigma 1.5 px at 256 px
    instrument: float  # probability of an instrument
    resolution: tuple[float, float]  # sensor pixels per frame pixel (log-uniform; 1: the sensor fills the frame)
    lift: tuple[float, float]  # black-level lift, grey levels (veiling glare and the processor's pedestal)
    contrast: tuple[float, float]  # the processor's contrast: slope of the tone curve about the frame's mean


@dataclass(frozen=True)
class RealisticParams:
    """The ranges only level ``realistic`` draws from; the reasons are the field comments."""

    # Mucosa: blend of the texture toward pale yellow-pink (older, smoker and phantom airways are paler and
    # yellower than the nominal pink), and the fraction of the vessels' contrast removed, in the trachea's
    # ringed texture and in the bronchi's (real bronchial walls show few vessels; the trachea shows more).
    pale: tuple[float, float]
    vessel_fade_trachea: tuple[float, float]
    vessel_fade_bronchi: tuple[float, float]
    # Scope profiles (:class:`Profile`) by name, one drawn per episode with its weight.
    profiles: dict[str, Profile]
    # Mask: cut rectangle width and height (frame fractions) and corner cut, letterbox bar height (frame
    # fraction per bar), probability of pure black, else a dark grey level (processors show 0-25).
    rect_size: tuple[float, float]
    rect_cut: tuple[float, float]
    letterbox_bar: tuple[float, float]
    mask_black: float
    mask_grey: tuple[float, float]
    # Colour: red and green white-balance gains (blue's is the profile's, relative to green's).
    red: tuple[float, float]
    green: tuple[float, float]
    # The black level's colour (red, green, blue gains of the lift): per-channel offsets and the light's blue
    # scatter give the deep lumens and shadows of many scopes a blue to purple cast.
    lift_tint: tuple[tuple[float, float], tuple[float, float], tuple[float, float]]
    # Veiling glare: light scattered in the lens and the window spreads a fraction of the frame's mean colour
    # over the whole image, so deep lumens show the wall's dim colour rather than black.
    glare: tuple[float, float]
    # Instrument (forceps or needle sheath out of the working channel, fixed in the image as the channel is):
    # shaft width at the frame edge and tip distance from the centre (frame widths), grey level before
    # exposure (close to the light: near white), coil-stripe contrast.
    instrument_width: tuple[float, float]
    instrument_reach: tuple[float, float]
    instrument_grey: tuple[float, float]
    instrument_coil: tuple[float, float]
    # Sheath colour before the processor: green's and blue's gains relative to red's (white, translucent and
    # blue polymer sheaths; the processor's cast and saturation then act on it as on the wall).
    instrument_green: tuple[float, float]
    instrument_blue: tuple[float, float]
    # Mucus strands on the lens (soft, translucent, lit by the tip light): count, width (frame widths), opacity.
    strands: tuple[int, int]
    strand_width: tuple[float, float]
    strand_alpha: tuple[float, float]
    # Compression: probability of JPEG artefacts (recorded and streamed video) and the quality range.
    jpeg: float
    jpeg_quality: tuple[int, int]
    # Overlay: probability of each element (patient text, timestamp, icons, scale bar, coloured frame).
    overlay: dict[str, float]


REALISTIC = RealisticParams(
    pale=(0.0, 0.7),
    vessel_fade_trachea=(0.0, 0.5),
    vessel_fade_bronchi=(0.4, 0.95),
    profiles={
        "video": Profile(
            weight=0.5,
            mask_shapes=(0.0, 0.55, 0.15, 0.15, 0.15),
            saturation=(1.5, 8.0),
            gamma=(0.55, 1.0),
            brightness=(1.2, 2.5),  # often over-exposed: the red channel clips
            blue=(0.8, 1.15),
            sharpen=(1.0, 4.0),
            instrument=0.6,
            resolution=(0.6, 1.0),
            lift=(0.0, 15.0),  # processor video keeps saturated red nearly pure: green and blue stay low
            contrast=(0.8, 1.2),
        ),
        "crop": Profile(
            weight=0.5,
            mask_shapes=(0.7, 0.1, 0.1, 0.1, 0.0),
            saturation=(0.6, 1.6),
            gamma=(0.85, 1.25),
            brightness=(0.55, 0.9),
            blue=(0.85, 1.6),
            sharpen=(0.0, 0.6),
            instrument=0.15,
            resolution=(0.35, 1.0),
            lift=(0.0, 40.0),
            contrast=(0.4, 0.9),  # soft, flat crops: phantoms and low-contrast recordings
        ),
    },
    rect_size=(0.8, 1.0),
    rect_cut=(0.04, 0.15),
    letterbox_bar=(0.06, 0.16),
    mask_black=0.5,
    mask_grey=(3.0, 25.0),
    red=(0.95, 1.1),
    green=(0.8, 1.05),
    lift_tint=((0.5, 1.05), (0.6, 1.0), (0.9, 1.5)),
    glare=(0.0, 0.3),
    instrument_width=(0.15, 0.35),
    instrument_reach=(0.0, 0.3),
    instrument_grey=(200.0, 255.0),
    instrument_coil=(0.0, 0.35),
    instrument_green=(0.92, 1.0),
    instrument_blue=(0.95, 1.12),
    strands=(0, 2),
    strand_width=(0.006, 0.025),
    strand_alpha=(0.1, 0.35),
    jpeg=0.8,
    jpeg_quality=(25, 85),
    overlay={"text": 0.4, "timestamp": 0.4, "icons": 0.25, "scale_bar": 0.2, "frame": 0.1},
)


@dataclass(frozen=True)
class AppearanceConfig:
    """A level (``none``, ``mild``, ``strong``, ``realistic``), a switch per factor (all on by default) and a seed.

    ``AppearanceConfig("strong", noise=False)`` is strong without sensor noise; :meth:`only` keeps one
    factor; :meth:`parse` reads the command-line form ``LEVEL`` or ``LEVEL:FACTOR,FACTOR``. The factors of
    :data:`REALISTIC_FACTORS` exist only at level ``realistic`` (naming one at another level is an error).
    """

    level: str = "none"
    light: bool = True
    mucosa: bool = True
    specular: bool = True
    mucus: bool = True
    blur: bool = True
    distortion: bool = True
    vignetting: bool = True
    exposure: bool = True
    noise: bool = True
    mask: bool = True
    colour: bool = True
    instrument: bool = True
    strands: bool = True
    compression: bool = True
    overlay: bool = True
    resolution: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.level, str) or self.level not in LEVEL_NAMES:
            raise ValueError(f"unknown appearance level {self.level!r}; valid levels: {', '.join(LEVEL_NAMES)}")
        switches = [f for f in ALL_FACTORS if not isinstance(getattr(self, f), (bool, np.bool_))]
        if switches:
            bad = switches[0]
            raise ValueError(f"appearance factor {bad} must be True or False, got {getattr(self, bad)!r}")
        if isinstance(self.seed, (bool, np.bool_)) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"appearance seed must be an integer >= 0, got {self.seed!r}")

    @property
    def factors(self) -> frozenset[str]:
        """The factors in effect (none at level ``none``; the realistic-only ones only at ``realistic``)."""
        if self.level == "none":
            return frozenset()
        names = ALL_FACTORS if self.level == "realistic" else FACTORS
        return frozenset(f for f in names if getattr(self, f))

    @classmethod
    def only(cls, level: str, *factors: str, seed: int = 0) -> AppearanceConfig:
        """``level`` with just ``factors`` switched on."""
        bad = [f for f in factors if f not in ALL_FACTORS]
        if bad:
            raise ValueError(f"unknown appearance factor {bad[0]!r}; valid factors: {', '.join(ALL_FACTORS)}")
        extra = [f for f in factors if f in REALISTIC_FACTORS]
        if extra and level != "realistic" and level in LEVEL_NAMES:
            raise ValueError(f"appearance factor {extra[0]} exists only at level realistic, not at {level}")
        return cls(level, seed=seed, **{f: f in factors for f in ALL_FACTORS})

    @classmethod
    def parse(cls, text: str) -> AppearanceConfig:
        """``LEVEL`` (every factor) or ``LEVEL:FACTOR,FACTOR`` (only those), e.g. ``strong:noise,blur``."""
        level, _, factors = text.partition(":")
        return cls.only(level, *[f.strip() for f in factors.split(",") if f.strip()]) if factors else cls(level)

    def to_json(self) -> dict[str, Any]:
        return {"level": self.level, "factors": sorted(self.factors), "seed": self.seed}


def appearance_arg(text: str) -> AppearanceConfig:
    """argparse ``type=`` for ``--appearance LEVEL[:FACTOR,...]`` (a bad value is a one-line usage error)."""
    try:
        return AppearanceConfig.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


APPEARANCE_HELP = (
    f"appearance randomization: {'|'.join(LEVEL_NAMES)}, optionally with only some factors "
    f"as LEVEL:FACTOR,... (factors: {', '.join(FACTORS)}; realistic also: {', '.join(REALISTIC_FACTORS)}); "
    "default none"
)


def as_config(appearance: str | AppearanceConfig) -> AppearanceConfig:
    """A config from a level name (or ``LEVEL:FACTOR,...``) or a config."""
    if isinstance(appearance, AppearanceConfig):
        return appearance
    if not isinstance(appearance, str):
        raise ValueError(
            f"appearance must be a level name ({', '.join(LEVEL_NAMES)}) or an AppearanceConfig, got {appearance!r}"
        )
    return AppearanceConfig.parse(appearance)


@dataclass
class EpisodeDraw:
    """What one episode drew (recorded in ``meta.json``); fields of switched-off factors keep their neutral values."""

    light_gain: float = 1.0
    falloff_gain: float = 1.0
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    texture_seed: int | None = None
    texture_contrast: float = 1.0
    highlight: float = 0.0
    shininess: float = 0.0
    patches: int = 0
    bubbles: int = 0
    exposure_fraction: float = 0.0
    distortion: float = 0.0
    vignetting_edge: float = 1.0
    exposure_target: float | None = None
    shot: float = 0.0
    read: float = 0.0
    mask: str | None = None
    mask_size: float = 0.0


@dataclass
class RealisticDraw:
    """What level ``realistic`` drew besides :class:`EpisodeDraw` (recorded in ``meta.json`` beside it)."""

    profile: str | None = None
    pale: float = 0.0
    vessel_fade: tuple[float, float] = (0.0, 0.0)  # trachea, bronchi
    mask_grey: float = 0.0
    rect_size: tuple[float, float] = (1.0, 1.0)
    saturation: float = 1.0
    gamma: float = 1.0
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    lift: float = 0.0
    contrast: float = 1.0
    lift_tint: tuple[float, float, float] = (1.0, 1.0, 1.0)  # the black level's red, green, blue
    glare: float = 0.0
    sharpen: float = 0.0
    instrument: dict[str, Any] | None = None  # angle (rad, image x right, y up), skew, width, reach, grey, coil, tint
    strands: list[dict[str, Any]] | None = None
    jpeg_quality: int | None = None
    resolution: float = 1.0  # sensor pixels per frame pixel
    overlay: list[str] | None = None
    overlay_colour: tuple[int, int, int] = (255, 255, 255)
    overlay_text: list[str] | None = None
    clock: int = 0  # seconds after midnight at the episode's first frame


def _uniform(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    return float(rng.uniform(*bounds))


class Appearance:
    """Applies one :class:`AppearanceConfig` to an environment's model and frames.

    Lifecycle (what :class:`~envs.bronchoscopy_env.BronchoscopyEnv` calls): :meth:`extend_scene` on the spec
    before compiling (adds the bubble spheres), :meth:`attach` to the compiled model, :meth:`reset` at each
    episode start, :meth:`render` for each frame (in place of ``camera.render``); :meth:`warp` maps label
    images (segmentation, depth) through the same geometry as the frames.
    """

    def __init__(self, config: AppearanceConfig) -> None:
        self.config = config
        self.factors = config.factors
        self.params = LEVELS.get(config.level)
        self.extra = REALISTIC if config.level == "realistic" else None
        self.draw = EpisodeDraw()
        self.xdraw = RealisticDraw()
        self._frame_index = 0
        self._rng: np.random.Generator | None = None
        self._bubble_ids = self._bubbles_active = np.zeros(0, dtype=int)
        self._gain: float | None = None  # auto-exposure state
        self._prev_pose: tuple[np.ndarray, np.ndarray] | None = None  # camera at the last frame (motion blur)
        self._maps_for: tuple[int, int] | None = None  # frame size the pixel maps were made for
        self._instrument = self._strands = None  # (colour, alpha) layers of level realistic

    @property
    def active(self) -> bool:
        return bool(self.factors)

    # ------------------------------------------------------------------ set-up
    def extend_scene(self, spec: mujoco.MjSpec) -> None:
        """Add the bubble spheres (only with ``mucus``): as many as the level can draw, placed at reset."""
        if "mucus" not in self.factors:
            return
        p = self.params
        spec.add_material(name="bubble", rgba=[0.95, 0.95, 0.92, 0.35], specular=1.0, shininess=1.0, reflectance=0.0)
        # Spheres are the only primitives drawn; 16 x 10 facets look round at a few pixels and cost a third
        # of the default.
        spec.visual.quality.numslices, spec.visual.quality.numstacks = 16, 10
        body = spec.worldbody.add_body(name="mucus")
        for k in range(p.bubble_clusters * p.bubbles_per_cluster[1]):
            # Placed off the body origin: a geom created at its body's frame is compiled as moving with the
            # body, and its position could not be changed afterwards.
            body.add_geom(
                name=f"bubble_{k}",
                type=mujoco.mjtGeom.mjGEOM_SPHERE,
                size=[p.bubble_radius[0], 0, 0],
                pos=[0.0, 0.0, 1.0],
                contype=0,
                conaffinity=0,
                mass=0.0,
                group=HIDDEN_GROUP,
                material="bubble",
            )

    def attach(self, model: mujoco.MjModel, anatomy: Anatomy, camera: str, breathing: Breathing | None = None) -> None:
        """Bind to the compiled model (and the airway's :class:`envs.breathing.Breathing`, whose motion the
        bubbles and the blur follow); remembers the nominal values every episode's draws scale."""
        self.model, self.anatomy, self.camera, self._breathing = model, anatomy, camera, breathing
        self._light = model.light(LIGHT).id
        self._diffuse = model.light_diffuse[self._light].copy()
        self._specular_light = model.light_specular[self._light].copy()
        self._attenuation = model.light_attenuation[self._light].copy()
        self._mats = [model.material(n).id for n in TEXTURES]
        self._mat_rgba = model.mat_rgba[self._mats].copy()
        self._tex = {n: model.texture(n).id for n in TEXTURES}
        self._tex_nominal = {n: self._texture(t).copy() for n, t in self._tex.items()}
        if "mucus" in self.factors:
            self._bubble_ids = np.array(
                [
                    model.geom(f"bubble_{k}").id
                    for k in range(self.params.bubble_clusters * self.params.bubbles_per_cluster[1])
                ]
            )
            verts = [m.vertices for m in anatomy.visual.values()]
            norms = [m.normals for m in anatomy.visual.values()]
            self._wall = np.concatenate(verts), np.concatenate(norms)  # normals point into the lumen
        self._fovy = math.radians(float(model.cam_fovy[model.camera(camera).id]))

    def _texture(self, texid: int) -> np.ndarray:
        m = self.model
        h, w, c = int(m.tex_height[texid]), int(m.tex_width[texid]), int(m.tex_nchannel[texid])
        a = int(m.tex_adr[texid])
        return m.tex_data[a : a + h * w * c].reshape(h, w, c)

    # ------------------------------------------------------------------ episode
    def reset(self, np_random: np.random.Generator, camera: TipCamera | None) -> None:
        """Draw this episode's appearance and apply it to the model (and to ``camera``'s GL textures)."""
        if not self.active:
            return
        self._rng = rng = np.random.default_rng([self.config.seed, int(np_random.integers(2**63))])
        p, on, d = self.params, self.factors, EpisodeDraw()
        m = self.model
        if "light" in on:
            d.light_gain = _uniform(rng, p.light_gain)
            d.falloff_gain = float(np.exp(rng.uniform(*np.log(p.falloff_gain))))
        m.light_diffuse[self._light] = self._diffuse * d.light_gain
        m.light_specular[self._light] = self._specular_light * d.light_gain
        m.light_attenuation[self._light] = self._attenuation * [1.0, 1.0, d.falloff_gain]
        if "mucosa" in on:
            d.tint = tuple(float(x) for x in rng.uniform(1.0 - p.tint, 1.0, 3))
            d.texture_seed = int(rng.integers(1, 2**31))
            d.texture_contrast = _uniform(rng, p.texture_contrast)
            if self.extra is not None:
                x = self.xdraw = RealisticDraw()
                x.pale = _uniform(rng, self.extra.pale)
                x.vessel_fade = (
                    _uniform(rng, self.extra.vessel_fade_trachea),
                    _uniform(rng, self.extra.vessel_fade_bronchi),
                )
        elif self.extra is not None:
            self.xdraw = RealisticDraw()
        m.mat_rgba[self._mats, :3] = self._mat_rgba[:, :3] * np.array(d.tint)
        if "specular" in on:
            d.highlight, d.shininess = _uniform(rng, p.highlight), _uniform(rng, p.shininess)
        if on & {"mucosa", "mucus"}:
            self._paint_textures(rng, d, camera)
        if "mucus" in on:
            self._place_bubbles(rng, d)
        if "blur" in on:
            d.exposure_fraction = _uniform(rng, p.exposure_fraction)
        if "distortion" in on:
            d.distortion = _uniform(rng, p.distortion)
        if "vignetting" in on:
            d.vignetting_edge = _uniform(rng, p.vignetting_edge)
        if "exposure" in on:
            d.exposure_target = _uniform(rng, p.exposure_target)
        if "noise" in on:
            d.shot, d.read = _uniform(rng, p.shot), _uniform(rng, p.read)
        if "mask" in on and self.extra is None:
            d.mask = "octagon" if rng.uniform() < p.octagon else "round"
            d.mask_size = _uniform(rng, p.octagon_cut if d.mask == "octagon" else p.mask_diameter)
        if self.extra is not None:
            self._draw_realistic(rng, d)
        self._frame_index = 0
        self.draw = d
        self._gain = None
        self._prev_pose = None
        self._maps_for = None

    def _paint_textures(self, rng: np.random.Generator, d: EpisodeDraw, camera: TipCamera | None) -> None:
        """New mucosa textures (``mucosa``) and darker wet patches (``mucus``), written into the model."""
        p = self.params
        if "mucus" in self.factors:
            d.patches = p.patches
        for name, texid in self._tex.items():
            if d.texture_seed is not None:
                img = mucosa_texture(d.texture_seed, size=TEXTURE_SIZE, rings=TEXTURES[name]).astype(np.float32)
                mean = img.reshape(-1, 3).mean(axis=0)
                img = mean + d.texture_contrast * (img - mean)
            else:
                img = self._tex_nominal[name].astype(np.float32)
            if self.extra is not None and "mucosa" in self.factors:
                x = self.xdraw
                img = _fade_vessels(img, x.vessel_fade[0] if TEXTURES[name] else x.vessel_fade[1])
                img = img * (1.0 - x.pale) + x.pale * PALE_MUCOSA
            for _ in range(d.patches):
                img *= 1.0 - _wrapped_blob(
                    rng, img.shape[0], _uniform(rng, p.patch_radius), _uniform(rng, p.patch_depth)
                )[..., None] * [0.9, 1.0, 1.0]
            self._texture(texid)[:] = np.clip(np.rint(img), 0, 255).astype(np.uint8)
            if camera is not None:
                camera.upload_texture(texid)

    def _place_bubbles(self, rng: np.random.Generator, d: EpisodeDraw) -> None:
        """Clusters of small spheres on the wall, a third of each one's diameter sunk into it.

        A cluster's centre is a random vertex of the visual wall; its bubbles are scattered over a 1.5 mm
        disc in the wall's tangent plane there and put back onto the wall along the lumen field's normal
        (one Newton step on the signed distance: the wall bends little over 1.5 mm).
        """
        p, m = self.params, self.model
        verts, norms = self._wall
        field = self.anatomy.field
        m.geom_group[self._bubble_ids] = HIDDEN_GROUP
        placed = []
        for _ in range(p.bubble_clusters):
            v = int(rng.integers(len(verts)))
            n = norms[v] / np.linalg.norm(norms[v])
            t1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
            t1 /= np.linalg.norm(t1)
            t2 = np.cross(n, t1)
            count = int(rng.integers(p.bubbles_per_cluster[0], p.bubbles_per_cluster[1] + 1))
            radius, angle = 0.0015 * np.sqrt(rng.uniform(size=count)), rng.uniform(0.0, 2.0 * np.pi, count)
            pts = verts[v] + (radius * np.cos(angle))[:, None] * t1 + (radius * np.sin(angle))[:, None] * t2
            outward = field.gradient(pts)
            pts = pts - field.sample(pts)[:, None] * outward
            for q, out in zip(pts, outward):
                placed.append((q, out, _uniform(rng, p.bubble_radius)))
        for gid, (q, out, r) in zip(self._bubble_ids, placed):
            m.geom_size[gid, 0] = m.geom_rbound[gid] = r
            m.geom_pos[gid] = q - out * (r / 3.0)
            m.geom_group[gid] = SHOWN_GROUP
        d.bubbles = len(placed)
        self._bubbles_active = self._bubble_ids[: len(placed)]

    def _draw_realistic(self, rng: np.random.Generator, d: EpisodeDraw) -> None:
        """The draws of level ``realistic``'s mask shapes and extra factors (after every other draw)."""
        q, on, x = self.extra, self.factors, self.xdraw
        p = self.params
        names = list(q.profiles)
        x.profile = names[int(rng.choice(len(names), p=[q.profiles[n].weight for n in names]))]
        prof = q.profiles[x.profile]
        if "mask" in on:
            d.mask = MASK_SHAPES[int(rng.choice(len(MASK_SHAPES), p=prof.mask_shapes))]
            if d.mask == "round":
                d.mask_size = _uniform(rng, p.mask_diameter)
            elif d.mask == "octagon":
                d.mask_size = _uniform(rng, p.octagon_cut)
            elif d.mask == "cut_rect":
                x.rect_size = (_uniform(rng, q.rect_size), _uniform(rng, q.rect_size))
                d.mask_size = _uniform(rng, q.rect_cut)
            elif d.mask == "letterbox":
                d.mask_size = _uniform(rng, q.letterbox_bar)
            x.mask_grey = 0.0 if rng.uniform() < q.mask_black else _uniform(rng, q.mask_grey)
        if "colour" in on:
            x.saturation = float(np.exp(rng.uniform(*np.log(prof.saturation))))
            x.gamma = _uniform(rng, prof.gamma)
            red, green = _uniform(rng, q.red), _uniform(rng, q.green)
            blue, gain = _uniform(rng, prof.blue), _uniform(rng, prof.brightness)
            x.white_balance = (red * gain, green * gain, green * blue * gain)  # channel gains, brightness included
            x.lift, x.sharpen = _uniform(rng, prof.lift), _uniform(rng, prof.sharpen)
            x.glare = _uniform(rng, q.glare)
            x.lift_tint = tuple(_uniform(rng, b) for b in q.lift_tint)
            x.contrast = _uniform(rng, prof.contrast)
        if "instrument" in on and rng.uniform() < prof.instrument:
            x.instrument = {
                "angle": float(rng.uniform(-np.pi, np.pi)),
                "skew": float(rng.uniform(-0.35, 0.35)),
                "width": _uniform(rng, q.instrument_width),
                "reach": _uniform(rng, q.instrument_reach),
                "grey": _uniform(rng, q.instrument_grey),
                "coil": _uniform(rng, q.instrument_coil),
                "tint": (1.0, _uniform(rng, q.instrument_green), _uniform(rng, q.instrument_blue)),
            }
        if "strands" in on:
            x.strands = [
                {
                    "points": rng.uniform(-0.1, 1.1, (3, 2)).round(4).tolist(),  # Bezier control points, frame units
                    "width": _uniform(rng, q.strand_width),
                    "alpha": _uniform(rng, q.strand_alpha),
                }
                for _ in range(int(rng.integers(q.strands[0], q.strands[1] + 1)))
            ]
        if "resolution" in on:
            x.resolution = float(np.exp(rng.uniform(*np.log(prof.resolution))))
        if "compression" in on and rng.uniform() < q.jpeg:
            x.jpeg_quality = int(rng.integers(q.jpeg_quality[0], q.jpeg_quality[1] + 1))
        if "overlay" in on:
            x.overlay = [k for k, prob in q.overlay.items() if rng.uniform() < prob]
            x.overlay_colour = OVERLAY_COLOURS[int(rng.integers(len(OVERLAY_COLOURS)))]
            x.overlay_text = [
                f"ID {int(rng.integers(10**7)):07d}",
                f"{''.join(chr(65 + int(c)) for c in rng.integers(0, 26, 2))}-{int(rng.integers(100, 999))}",
                f"Enh A{int(rng.integers(1, 9))}  Iris {('AUTO', 'PEAK', 'AVE')[int(rng.integers(3))]}",
            ]
            x.clock = int(rng.integers(7 * 3600, 18 * 3600))

    # ------------------------------------------------------------------ frames
    def _geometry(self, h: int, w: int) -> None:
        """Per-episode pixel maps for this frame size: distortion remap, vignetting and mask."""
        d = self.draw
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
        self._grid = xs, ys
        cx, cy, half = (w - 1) / 2.0, (h - 1) / 2.0, w / 2.0
        nx, ny = (xs - cx) / half, (ys - cy) / half
        r2 = nx * nx + ny * ny
        f = 0.5 * h / math.tan(0.5 * self._fovy)
        self._secant = np.sqrt(1.0 + ((xs - cx) ** 2 + (ys - cy) ** 2) / f**2)  # 1 / cos(angle off the axis)
        m, light = self.model, self._light
        cos = 1.0 / self._secant
        cone = cos >= math.cos(math.radians(m.light_cutoff[light]))
        self._spot = np.where(cone, cos ** m.light_exponent[light], 0.0).astype(np.float32) * np.float32(
            d.highlight * 255.0
        )
        iy, ix = (np.linspace(0, n - 1, GLINT_GRID).round().astype(int) for n in (h, w))
        gx, gy = np.meshgrid((ix - cx) / f, -(iy - cy) / f)
        self._glint_grid = iy, ix, np.stack([gx, gy, -np.ones_like(gx)], axis=-1)  # camera-frame rays, unit depth
        self._maps = None
        if d.distortion > 0.0:
            px, py = FrameGeometry(h, w, math.degrees(self._fovy), d.distortion).to_pinhole(xs, ys)
            self._maps = (px.astype(np.float32), py.astype(np.float32))
        a = d.vignetting_edge**-0.5 - 1.0  # (1 + a r^2)^-2 = edge at r = 1, a cos^4-like profile
        self._vignette = ((1.0 + a * r2) ** -2).astype(np.float32)[..., None] if d.vignetting_edge < 1.0 else None
        self._mask = None
        if d.mask is not None and d.mask != "crop":
            self._mask = mask_image(d.mask, h, w, d.mask_size, self.xdraw.rect_size)[..., None]
        self._instrument = self._strands = None
        if self.extra is not None:
            x = self.xdraw
            if x.instrument is not None:
                # The processor is white-balanced on white: the sheath shows its own tint, whatever the
                # cast the white balance gives the wall.
                wb = np.asarray(x.white_balance)
                tint = np.asarray(x.instrument["tint"]) * wb.max() / wb
                self._instrument = instrument_layer(h, w, **{**x.instrument, "tint": tuple(tint)})
            if x.strands:
                self._strands = strand_layer(h, w, x.strands)
        self._maps_for = (h, w)

    def _motion_flow(self, h: int, w: int, pose: tuple[np.ndarray, np.ndarray], radius: float) -> np.ndarray | None:
        """Pixel displacement (h, w, 2) from where each pixel's scene point was one frame ago to where it is now.

        Depth comes from a tube model: a camera on the axis of a tube of the local lumen radius R sees, at
        normalized image radius rho, the wall at depth R / rho (the lumen centre is far and does not move).
        Computed on a 17 x 17 grid and interpolated (the flow of a rigid motion is smooth).
        """
        if self._prev_pose is None:
            return None
        (pp, rp), (pc, rc) = self._prev_pose, pose
        f = 0.5 * h / math.tan(0.5 * self._fovy)
        gy, gx = np.meshgrid(np.linspace(0, h - 1, 17), np.linspace(0, w - 1, 17), indexing="ij")
        x, y = (gx - (w - 1) / 2) / f, -(gy - (h - 1) / 2) / f
        depth = radius / np.maximum(np.hypot(x, y), radius / 0.08)  # the far lumen at most 80 mm away
        cam_pts = np.stack([x * depth, y * depth, -depth], axis=-1)
        world = pp + cam_pts @ rp.T
        now = (world - pc) @ rc
        ahead = -now[..., 2]
        valid = ahead > 1e-4
        u = np.where(valid, (w - 1) / 2 + f * now[..., 0] / np.maximum(ahead, 1e-4), gx)
        v = np.where(valid, (h - 1) / 2 - f * now[..., 1] / np.maximum(ahead, 1e-4), gy)
        flow = np.stack([u - gx, v - gy], axis=-1).astype(np.float32)
        return cv2.resize(flow, (w, h), interpolation=cv2.INTER_LINEAR)  # (h, w, 2): x and y displacement

    def _blur(self, img: np.ndarray, flow: np.ndarray) -> np.ndarray:
        """Average of the frame sampled along the last ``exposure_fraction`` of each pixel's motion.

        2^k samples, spaced so that they span the smear, by k rounds of averaging the image with itself
        shifted by the doubling step (k remaps instead of 2^k; the flow of a rigid motion varies slowly, so
        shifting a shifted average lands where direct samples would). Up to 16 samples: smears longer than
        16 pixels keep gaps narrower than their own length / 15.
        """
        e = self.draw.exposure_fraction
        length = float(np.abs(flow).max()) * e
        if length < 0.5:
            return img
        rounds = min(4, max(1, math.ceil(math.log2(length + 1.0))))
        step = e / (2**rounds - 1)
        xs, ys = self._grid
        fx, fy = cv2.split(flow)
        for j in range(rounds):
            s = step * 2**j
            shifted = cv2.remap(
                img, cv2.scaleAdd(fx, s, xs), cv2.scaleAdd(fy, s, ys), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
            )
            img = cv2.addWeighted(img, 0.5, shifted, 0.5, 0.0)
        return img

    def _highlights(self, img: np.ndarray, depth: np.ndarray, data: mujoco.MjData) -> np.ndarray:
        """Add the wet wall's specular glints (see the module docstring for the model)."""
        m, d, light = self.model, self.draw, self._light
        h, w = depth.shape
        cam = data.cam(self.camera)
        iy, ix, rays = self._glint_grid
        z = depth[iy[:, None], ix[None, :]]
        world = cam.xpos + (rays * z[..., None]) @ cam.xmat.reshape(3, 3).T
        rest = world.reshape(-1, 3) if self._breathing is None else self._breathing.to_rest(world.reshape(-1, 3))
        outward = self.anatomy.field.gradient(rest).reshape(world.shape)  # zero beyond the airway (background)
        view = cam.xpos - world
        n_dot_v = np.clip(-(outward * view).sum(axis=-1) / np.linalg.norm(view, axis=-1), 0.0, 1.0)
        shine = cv2.resize(
            (n_dot_v ** (128.0 * d.shininess)).astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR
        )
        dist = depth * self._secant  # along the ray: the light sits beside the camera
        c, lin, q = m.light_attenuation[light]
        glint = self._spot * shine / (c + lin * dist + q * dist * dist)
        return img + glint[..., None].astype(np.float32) * m.light_specular[light].astype(np.float32)

    def render(self, camera: TipCamera, data: mujoco.MjData) -> np.ndarray:
        """The tip camera's frame as this episode's scope shows it (exactly ``camera.render`` at level none)."""
        self._pose_bubbles(data)
        frame = camera.render(data)
        if not self.active:
            return frame
        h, w = frame.shape[:2]
        if self._maps_for != (h, w):
            self._geometry(h, w)
        d, p = self.draw, self.params
        img = frame.astype(np.float32)
        if d.highlight > 0.0:
            img = self._highlights(img, camera.last_depth(), data)
        cam = data.cam(self.camera)
        pose = (cam.xpos.copy(), cam.xmat.reshape(3, 3).copy())
        if d.exposure_fraction > 0.0:
            tip = self._breathing.to_rest(pose[0][None])[0] if self._breathing is not None else pose[0]
            loc = self.anatomy.centerline.locate(tip)
            flow = self._motion_flow(h, w, pose, float(self.anatomy.centerline.branches[loc.branch].radius[loc.index]))
            if flow is not None:
                img = self._blur(img, flow)
        self._prev_pose = pose
        for layer in (self._instrument, self._strands) if self.extra is not None else ():
            if layer is not None:  # fixed to the scope, in front of the scene: after the blur, before the optics
                img = img * (1.0 - layer[1]) + layer[0] * layer[1]
        if self._maps is not None:
            img = cv2.remap(img, *self._maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if self._vignette is not None:
            img *= self._vignette
        gain = 1.0
        if d.exposure_target is not None:
            luma = img @ np.array([0.299, 0.587, 0.114], np.float32)
            mean = (
                float((luma * self._mask[..., 0]).sum() / self._mask.sum())
                if self._mask is not None
                else float(luma.mean())
            )
            want = float(np.clip(d.exposure_target / max(mean, 1.0), *p.exposure_gain))
            self._gain = want if self._gain is None else self._gain + p.exposure_rate * (want - self._gain)
            gain = self._gain
            img *= gain
        if self.extra is not None and "colour" in self.factors:
            img = _colour(img, self.xdraw)
        if d.shot > 0.0 or d.read > 0.0:
            sigma = np.sqrt(gain * d.shot * np.maximum(img, 0.0) + (gain * d.read) ** 2)
            # OpenCV's normal generator, seeded from the episode's: a third of numpy's cost per frame. The
            # seed is set right before the draw, so other users of OpenCV's generator cannot shift it.
            cv2.setRNGSeed(int(self._rng.integers(2**31)))
            img += sigma * cv2.randn(np.empty((h, w * 3), np.float32), 0.0, 1.0).reshape(h, w, 3)
        if self.extra is not None:
            return self._finish_realistic(img)
        if self._mask is not None:
            img *= self._mask
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)

    def _finish_realistic(self, img: np.ndarray) -> np.ndarray:
        """Level ``realistic``'s video processor: mask of its grey level, overlay, then compression."""
        x = self.xdraw
        if x.resolution < 1.0:  # a sensor of fewer pixels than the frame, scaled up by the processor
            h, w = img.shape[:2]
            small = (max(2, round(w * x.resolution)), max(2, round(h * x.resolution)))
            img = cv2.resize(
                cv2.resize(img, small, interpolation=cv2.INTER_AREA), (w, h), interpolation=cv2.INTER_LINEAR
            )
        if self._mask is not None:
            img = img * self._mask + np.float32(x.mask_grey) * (1.0 - self._mask)
        out = np.clip(np.rint(img), 0, 255).astype(np.uint8)
        if x.overlay:
            draw_overlay(out, x, self._frame_index, self._mask)
        self._frame_index += 1
        if x.jpeg_quality is not None:
            ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, x.jpeg_quality])
            out = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
        return out

    def _pose_bubbles(self, data: mujoco.MjData) -> None:
        """Pose the bubbles for a render: moved with the breathing wall, hidden when far or behind the camera.

        Far bubbles would cost triangles, not pixels. Bubbles have no physics, so their drawn positions are
        written straight into ``data.geom_xpos`` (the next physics step recomputes them from the model).
        """
        ids = self._bubbles_active
        if not len(ids):
            return
        if self._breathing is not None:
            data.geom_xpos[ids] = self._breathing.to_world(self.model.geom_pos[ids])
        cam = data.cam(self.camera)
        rel = data.geom_xpos[ids] - cam.xpos
        ahead = rel @ -cam.xmat.reshape(3, 3)[:, 2]
        near = (np.linalg.norm(rel, axis=1) < BUBBLE_CULL) & (ahead > -0.001)
        self.model.geom_group[ids] = np.where(near, SHOWN_GROUP, HIDDEN_GROUP)

    def warp(self, image: np.ndarray, fill: float) -> np.ndarray:
        """A label image (segmentation, depth) through the frames' geometry: distortion, ``fill`` outside the mask."""
        if not self.factors & {"distortion", "mask", "instrument"}:
            return image
        h, w = image.shape[:2]
        if self._maps_for != (h, w):
            self._geometry(h, w)
        out = image
        if self._maps is not None:
            out = cv2.remap(image, *self._maps, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
        if self._mask is not None:
            out = np.where(self._mask[..., 0] >= 0.5, out, np.asarray(fill, dtype=image.dtype))
        if self.extra is not None and self._instrument is not None:  # the instrument hides the wall behind it
            out = np.where(self._instrument[1][..., 0] >= 0.5, np.asarray(fill, dtype=image.dtype), out)
        return out

    def to_json(self) -> dict[str, Any]:
        """The config and this episode's draws (for ``meta.json``)."""
        out = self.config.to_json()
        if self.active:
            out["episode"] = asdict(self.draw)
            if self.extra is not None:
                out["episode"]["realistic"] = asdict(self.xdraw)
        return out


def _wrapped_blob(rng: np.random.Generator, size: int, radius: float, depth: float) -> np.ndarray:
    """A soft elongated blob (peak ``depth``) at a random place of a tileable ``size`` square texture."""
    centre = rng.uniform(0, size, 2)
    angle = rng.uniform(0, np.pi)
    aspect = rng.uniform(1.0, 2.5)
    ax = np.arange(size, dtype=np.float32)
    dx = (ax[None, :] - centre[0] + size / 2) % size - size / 2
    dy = (ax[:, None] - centre[1] + size / 2) % size - size / 2
    c, s = math.cos(angle), math.sin(angle)
    q = ((dx * c + dy * s) / (radius * aspect)) ** 2 + ((-dx * s + dy * c) / radius) ** 2
    return (depth * np.exp(-0.5 * q)).astype(np.float32)


def mask_image(shape: str, h: int, w: int, size: float, rect: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
    """The scope's image mask (1 = image, 0 = mask) of ``shape`` (MASK_SHAPES), float32 (h, w), soft one-pixel edge.

    ``size``: the round mask's diameter (frame widths), the octagon's and the cut rectangle's corner cut
    (frame widths), the letterbox's bar height (frame heights per bar); ``rect``: the cut rectangle's width
    and height (frame fractions), centred.
    """
    if shape == "crop":
        return np.ones((h, w), np.float32)
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    ss = 4  # drawn at 4x and averaged: a one-pixel soft edge like a real mask's
    canvas = np.zeros((h * ss, w * ss), np.uint8)
    if shape == "round":
        cv2.circle(canvas, (int(cx * ss + ss / 2), int(cy * ss + ss / 2)), int(size * w * ss / 2), 255, -1)
    elif shape in ("octagon", "cut_rect"):
        c = size * w * ss
        W, H = w * ss - 1, h * ss - 1
        x0 = y0 = 0.0
        if shape == "cut_rect":
            x0, y0 = (1.0 - rect[0]) * W / 2.0, (1.0 - rect[1]) * H / 2.0
            W, H = W - x0, H - y0
        poly = np.array(
            [[x0 + c, y0], [W - c, y0], [W, y0 + c], [W, H - c], [W - c, H], [x0 + c, H], [x0, H - c], [x0, y0 + c]],
            np.int32,
        )
        cv2.fillConvexPoly(canvas, poly, 255)
    elif shape == "letterbox":
        bar = int(round(size * h * ss))
        canvas[bar : h * ss - bar] = 255
    else:
        raise ValueError(f"unknown mask shape {shape!r}; valid shapes: {', '.join(MASK_SHAPES)}")
    return cv2.resize(canvas, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0


def _fade_vessels(img: np.ndarray, fade: float) -> np.ndarray:
    """Lift ``fade`` of the texture's local dark detail (vessels are darker than the mucosa around them)."""
    if fade <= 0.0:
        return img
    pad = 24
    wrapped = np.pad(img, ((pad, pad), (pad, pad), (0, 0)), mode="wrap")  # textures tile: blur across the seam
    smooth = cv2.GaussianBlur(wrapped, (0, 0), 6.0)[pad:-pad, pad:-pad]
    return img - fade * np.minimum(img - smooth, 0.0)


def _channel_extremes(channels: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Each pixel's largest and smallest channel, from the (h, w) channels ``cv2.split`` gives of an image."""
    r, g, b = channels
    return cv2.max(cv2.max(r, g), b), cv2.min(cv2.min(r, g), b)


def _colour(img: np.ndarray, x: RealisticDraw) -> np.ndarray:
    """The video processor's edge enhancement, white balance, saturation, tone curve and black level.

    Saturation scales each pixel's distance from its brightest channel (HSV's S at constant V), so it
    changes colour without changing brightness, which the exposure and the tone curve set.
    """
    if x.glare > 0.0:
        img = img + np.float32(x.glare) * img.reshape(-1, 3).mean(axis=0)
    wb = np.asarray(x.white_balance, np.float32)
    # The largest channel gain acts before the sensor's clip, the white balance after it: bright sheaths
    # and glints clip to white and then take the white balance's faint tint, as in real processor video.
    img = np.minimum(img * wb.max(), np.float32(255.0))
    # Where two channels clipped the hue is lost: the processor does not saturate such highlights. (Channel
    # extremes by OpenCV on the split channels: numpy's reductions over a last axis of 3 cost three times more.)
    channels = cv2.split(img)
    top, bot = _channel_extremes(channels)
    mid = channels[0] + channels[1] + channels[2] - top - bot
    clipped = np.clip((mid - np.float32(225.0)) * np.float32(1.0 / 30.0), 0.0, 1.0)
    if x.sharpen > 0.0:
        sigma = 1.5 * img.shape[0] / 256.0
        img = cv2.addWeighted(img, 1.0 + x.sharpen, cv2.GaussianBlur(img, (0, 0), sigma), -x.sharpen, 0.0)
    img = img * (wb / wb.max())
    if x.saturation != 1.0:  # near-neutral (white sheaths) and clipped pixels keep their gain near 1
        top, bot = _channel_extremes(cv2.split(img))
        k = np.clip(((top - bot) / np.maximum(top, np.float32(1.0)) - np.float32(0.05)) * np.float32(4.0), 0.0, 1.0)
        smooth = k * k * (np.float32(3.0) - np.float32(2.0) * k) * (np.float32(1.0) - clipped)
        gain = (np.float32(1.0) + np.float32(x.saturation - 1.0) * smooth)[..., None]
        img = np.maximum(top[..., None] - gain * (top[..., None] - img), np.float32(0.0))
    if x.gamma != 1.0:
        img = np.float32(255.0) * cv2.pow(img * np.float32(1.0 / 255.0), x.gamma)
    if x.contrast != 1.0:
        mean = img.reshape(-1, 3).mean(axis=0)
        img = mean + np.float32(x.contrast) * (img - mean)
    if x.lift > 0.0:
        img = np.float32(x.lift) * np.asarray(x.lift_tint, np.float32) + img * np.float32(1.0 - x.lift / 255.0)
    return img


def instrument_layer(
    h: int,
    w: int,
    *,
    angle: float,
    skew: float,
    width: float,
    reach: float,
    grey: float,
    coil: float,
    tint: tuple[float, float, float] = (1.0, 0.98, 1.0),
) -> tuple[np.ndarray, np.ndarray]:
    """An instrument entering from the frame's edge toward its centre: (colour (h, w, 3), coverage (h, w, 1)).

    The shaft comes from the working channel beside the lens, so it enters from the side at ``angle`` (image
    x right, y up), its axis turned by ``skew``, ``width`` (frame widths) wide at the edge and narrowing with
    distance, its tip ``reach`` frame widths from the centre. Shaded as a lit cylinder with a specular
    stripe, coil ridges of contrast ``coil`` and a dark metal tip; ``tint`` is its colour (red, green, blue gains).
    """
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    e = np.array([math.cos(angle), -math.sin(angle)])
    tip = np.array([cx, cy]) + reach * w * e
    entry = np.array([cx, cy]) + 0.8 * w * np.array(
        [math.cos(angle + skew), -math.sin(angle + skew)]
    )  # beyond the frame's edge
    length = float(np.linalg.norm(entry - tip))
    u = (tip - entry) / length
    n = np.array([-u[1], u[0]])
    s = (xs - entry[0]) * u[0] + (ys - entry[1]) * u[1]
    t = (xs - entry[0]) * n[0] + (ys - entry[1]) * n[1]
    half = 0.5 * width * w * (1.0 - 0.55 * np.clip(s / length, 0.0, 1.0))
    half_tip = 0.5 * width * w * 0.45
    shaft = np.clip(0.5 + half - np.abs(t), 0.0, 1.0) * np.clip(0.5 + length - s, 0.0, 1.0)
    cap = np.clip(0.5 + half_tip - np.hypot(xs - tip[0], ys - tip[1]), 0.0, 1.0)
    alpha = np.maximum(shaft * (s > 0), cap)
    q = np.clip(t / np.maximum(half, 1.0), -1.0, 1.0)
    lum = grey * (0.45 + 0.55 * np.sqrt(1.0 - q * q)) + 60.0 * np.exp(-(((q + 0.35) / 0.15) ** 2))
    period = max(2.0, 0.12 * width * w)
    lum *= 1.0 - coil * (0.5 + 0.5 * np.cos(2.0 * np.pi * s / period * (1.0 + 0.8 * s / length)))
    lum = np.where(s > length - 0.6 * half_tip, lum * 0.35, lum)  # metal tip
    colour = lum[..., None] * np.asarray(tint, np.float32)
    return colour.astype(np.float32), alpha.astype(np.float32)[..., None]


def strand_layer(h: int, w: int, strands: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    """Mucus strands on the lens: soft whitish curves with a brighter core, (colour (h, w, 3), opacity (h, w, 1))."""
    alpha = np.zeros((h, w), np.float32)
    core = np.zeros((h, w), np.float32)
    t = np.linspace(0.0, 1.0, 40)[:, None]
    for st in strands:
        p0, p1, p2 = (np.asarray(p) * [w, h] for p in st["points"])
        pts = ((1 - t) ** 2 * p0 + 2 * (1 - t) * t * p1 + t**2 * p2).astype(np.int32)[None]
        thick = max(1, int(round(st["width"] * w)))
        layer = np.zeros((h, w), np.float32)
        cv2.polylines(layer, pts, False, float(st["alpha"]), thick, cv2.LINE_AA)
        alpha = np.maximum(alpha, layer)
        cv2.polylines(core, pts, False, 1.0, max(1, thick // 3), cv2.LINE_AA)
    alpha = cv2.GaussianBlur(alpha, (0, 0), 2.0 * h / 256.0)  # out of focus: on the lens
    core = cv2.GaussianBlur(core, (0, 0), 1.2 * h / 256.0)
    colour = (200.0 + 55.0 * core)[..., None] * np.array([1.0, 0.98, 0.92], np.float32)
    return colour.astype(np.float32), alpha[..., None]


def draw_overlay(out: np.ndarray, x: RealisticDraw, frame: int, mask: np.ndarray | None) -> None:
    """The video processor's overlay, drawn in place on the uint8 frame: text, timestamp, icons, scale bar, frame."""
    h, w = out.shape[:2]
    scale = h / 512.0
    font, colour = cv2.FONT_HERSHEY_SIMPLEX, x.overlay_colour
    line = max(10, int(22 * scale))
    thick = max(1, int(round(scale * 1.2)))
    if "text" in x.overlay:
        for k, text in enumerate(x.overlay_text):
            cv2.putText(out, text, (4, line * (k + 1)), font, 0.5 * scale, colour, thick, cv2.LINE_AA)
    if "timestamp" in x.overlay:
        sec = x.clock + frame // 30
        stamp = f"{sec // 3600:02d}:{sec // 60 % 60:02d}:{sec % 60:02d}"
        cv2.putText(out, stamp, (4, h - 6), font, 0.5 * scale, colour, thick, cv2.LINE_AA)
    if "icons" in x.overlay:
        r = max(2, int(8 * scale))
        cv2.circle(out, (w - 3 * r, 2 * r), r, colour, -1, cv2.LINE_AA)
        cv2.rectangle(out, (w - 7 * r, r), (w - 5 * r, 3 * r), (255, 120, 60), -1)
    if "scale_bar" in x.overlay:
        y, x0, x1 = h - 8, w - max(12, int(90 * scale)), w - 6
        cv2.line(out, (x0, y), (x1, y), colour, thick)
        for xx in (x0, x1):
            cv2.line(out, (xx, y - max(2, int(6 * scale))), (xx, y), colour, thick)
    if "frame" in x.overlay:
        pad = max(1, int(3 * scale))
        cv2.rectangle(out, (pad, pad), (w - 1 - pad, h - 1 - pad), (60, 200, 90), thick)
