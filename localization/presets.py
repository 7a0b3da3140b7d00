"""The localizer's presets: ``default`` (BronchoTop as it ships), ``paper`` (the paper as written) and ``view``.

A :class:`LocalizerConfig` is a frozen record of every choice :class:`~localization.pipeline.BronchoTop`
makes that the presets differ in; ``BronchoTop.from_config(PRESETS[name])``, ``BronchoTop.default()``
and ``BronchoTop.paper()`` build them, and ``--localizer paper|default|view`` chooses one on every command
that runs the localizer. The field defaults are the shipped localizer, so ``LocalizerConfig()`` is the
``default`` preset and ``BronchoTop()`` is ``BronchoTop.default()``.

``paper`` follows ``../shared/paper/bronchotop.tex`` (Sec. III; "L105" is its line 105), module by
module. Where the text is silent it takes the paper's authors' implementation (``bronchotop_main.py``,
``utils_bronchotrack.py`` and ``motrackers/`` of github.com/ropertunizar/bronchotop, "their code"
below), and only where that does not apply here the shipped localizer:

* **A.** Grayscale, K-means with K = 5, the darkest cluster is the lumen (L105; always taken, as in their
  code), its connected components are the lumens, boxed whole (L105, L215; no merging of pieces, no
  shape filters): :class:`~localization.detection.LumenDetector`. The text gives neither a smallest
  component nor a morphological step; as in their code for simulated frames, a component is kept when
  it covers 1 % of the frame (of its field of view where it has a mask; ``min_area_fraction=0.01``; their
  real frames use 2 %) and the mask is not opened (``open_speckle=False``). IoU tracker, IoU > 0.3, a
  track removed after ``M_track`` = 5 missed frames (L105), no merge rule. L105 names no track confirmation,
  but L252 says "the sporadic false positives are filtered out by our temporal tracking", which a tracker that
  reports every detection at once does not do, and their code uses a track only once it has been seen in 5
  frames: ``min_hits`` = 5 (5 consecutive frames here; theirs counts the frames a live track was seen).
* **B.** The children and grandchildren of S_{t-1} are the labels (L111); the tracked boxes, ordered left
  to right by centre, take them in the tree model's order (L112), the children while the lumens in view
  are at most as many, children and grandchildren when more (L118, Fig. 4), and a label stays with its
  track (L112). Which child's grandchildren, the text does not say; as in their code, the child whose
  labelled lumen lies nearest the new ones (:func:`~localization.association.associate_paper`). A lone
  lumen takes no new label: L139 reads the entry from the count going "back to one", i.e. from a lumen
  labelled while two or more were tracked.
* **C.** The recursive Bayes update (L124-L126) with ``Z_t`` the numbers of active and inactive tracked
  lumens (L124) and ``d_t`` forward or backward from the flow on every frame with any motion (L124, L132:
  two directions, no dead band); the transition moves to a child forward, to the parent backward, or
  stays (L133). The likelihood (:class:`~localization.bayes.TopologicalFilter`, ``likelihood="count"``):
  forward, one active lumen left, labelled inside a child, is the entry into it, strong while the other
  tracks are kept inactive and weaker once they are dropped (L139); backward, the count rising from one to
  two or more is the parent (L141); no count over several frames, no lumen position or size and no
  retraction rule, since the text gives none; one unit of evidence a frame.
* **D.** When the argmax leaves S_{t-1} (L145-L146), the siamese score of the frame against the last one
  with two or more active lumens (forward, L149) or with one (backward, L150); below the threshold the
  probability updates are on hold for ``n_f`` = 10 frames (L152, L154) and the switch is kept if the
  active count is then exactly I_change's (L152): :class:`~localization.switch.SwitchVerifier` with
  ``recount="count"``, ``fold=False``.

From the shipped localizer, where neither the text nor their code gives what runs here: the
field-of-view mask of real frames (their code leaves black pixels out of K-means), the optimal track
assignment (theirs is Hungarian on IoU as well), the filter's time constants (chosen on training
sequences, :mod:`localization.tuning`; their code writes its likelihood into the posterior and has none),
DIS flow instead of RAFT (L132; no weights for it here) and the siamese weights and threshold of
``localization/weights/siamese.pt``. Their code also runs its simulated sequences at every third frame;
``paper`` runs every frame it is given.

``benchmarks.presets`` measures the presets on the simulated test sequences (``docs/results.md``,
"Localizer presets"). On the two training sequences BT with ``paper`` scores 80 %: the 1 % smallest
component and the 5-frame confirmation keep the plain darkest cluster's one-frame dark pieces of the
upper trachea from being tracked, labelled and, when one is lost again, read as the entry into a main
bronchus (4 % with neither, 56 % with only the detector as in their code, 47 % with only the confirmation).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from localization.association import ASSOCIATIONS
from localization.detection import LumenDetector
from localization.flow import DEAD_BAND
from localization.tracking import BRONCHOTOP


@dataclass(frozen=True)
class LocalizerConfig:
    """Every setting the presets differ in; the defaults are the shipped localizer (``default``).

    ``detector_params`` go to :class:`~localization.detection.LumenDetector` (each localizer gets its own,
    :meth:`make_detector`), ``filter_params`` to :class:`~localization.bayes.TopologicalFilter` and
    ``verifier_params`` to :class:`~localization.switch.SwitchVerifier`, as (name, value) pairs (empty: the
    class defaults, which are the shipped values). ``association``: module B's rule
    (:data:`~localization.association.ASSOCIATIONS`). ``branching_reference``: module D's forward reference
    is the last frame showing the branching point (True, :mod:`localization.pipeline`) or the last with two
    or more active lumens. ``weak_boxes``: module A's components that fail only its fill test may continue a
    lumen tracked in the last frame (:mod:`localization.tracking`, "Weak boxes"); on in ``view``, off in
    ``default`` and ``paper`` (``docs/design-notes.md`` gives what it gains in CT airways and costs in
    procedural ones).
    ``recent_first``: the tracker matches the tracks seen in the last frame before the lost ones
    (:mod:`localization.tracking`, "Recent tracks first"); off in every preset, an option.
    ``motion_compensation``: the tracker moves its tracks' boxes with the image's motion between frames (the
    optical flow's similarity fit) before matching (:mod:`localization.tracking`, "Motion compensation"); on
    in ``view``, off in ``default`` and ``paper``.
    """

    name: str = "default"
    detector_params: tuple[tuple[str, Any], ...] = ()
    iou_threshold: float = 0.3
    max_lost: int = 5
    min_hits: int = BRONCHOTOP["min_hits"]
    split_merges: bool = BRONCHOTOP["split_merges"]
    association: str = "orifices"
    dead_band: float = DEAD_BAND
    filter_params: tuple[tuple[str, Any], ...] = ()
    verifier_params: tuple[tuple[str, Any], ...] = ()
    branching_reference: bool = True
    weak_boxes: bool = False
    recent_first: bool = False
    motion_compensation: bool = False

    def __post_init__(self) -> None:
        if self.association not in ASSOCIATIONS:
            raise ValueError(f"association must be one of {', '.join(ASSOCIATIONS)}, got {self.association!r}")

    def make_detector(self) -> LumenDetector:
        """A new module-A detector with this preset's settings."""
        return LumenDetector(**dict(self.detector_params))

    def as_dict(self) -> dict[str, Any]:
        """The settings as JSON-ready values (for result files)."""
        out = asdict(self)
        out["detector_params"] = dict(self.detector_params)
        out["filter_params"] = dict(self.filter_params)
        out["verifier_params"] = dict(self.verifier_params)
        return out


PRESETS: dict[str, LocalizerConfig] = {
    "paper": LocalizerConfig(
        name="paper",
        detector_params=(
            ("k", 5),
            ("max_dark_ratio", 1.0),
            ("min_fill", 0.0),
            ("max_aspect", 1e9),
            ("merge_fraction", 0.0),
            ("core_boxes", False),
            ("min_area_fraction", 0.01),
            ("open_speckle", False),
            ("luminance", "luma"),
        ),
        iou_threshold=0.3,
        max_lost=5,
        min_hits=5,
        split_merges=False,
        association="paper",
        dead_band=0.0,
        filter_params=(("likelihood", "count"), ("expansion_unit", None)),
        verifier_params=(("n_f", 10), ("recount", "count"), ("fold", False)),
        branching_reference=False,
    ),
    "default": LocalizerConfig(),
    "view": LocalizerConfig(
        name="view",
        association="view",
        filter_params=(("likelihood", "view"),),
        weak_boxes=True,
        motion_compensation=True,
    ),
}
"""The presets by name (module docstring). ``view`` is ``default`` with modules B and C under the view model
(module B's inference, :mod:`localization.view_association`, and module C's likelihood of the tracked lumens
under each reachable node's view, :mod:`localization.view_likelihood`), module A's weak boxes (``weak_boxes``)
and motion-compensated tracking (``motion_compensation``), the localizer being built towards; ``default``
ships."""

PRESET_NAMES = tuple(PRESETS)
PRESET_HELP = (
    "localizer preset: default (BronchoTop as it ships), paper (modules A-D as the paper writes them) or view "
    "(default with modules B and C under the view model, weak boxes and motion-compensated tracking); "
    "localization/presets.py; default default"
)


def preset(name: str) -> LocalizerConfig:
    """The preset called ``name``; a one-line ValueError listing them otherwise."""
    if name not in PRESETS:
        raise ValueError(f"unknown localizer {name!r}; valid: {', '.join(PRESET_NAMES)}")
    return PRESETS[name]
