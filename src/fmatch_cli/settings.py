"""Every tuned value of inference, in one typed tree.

`Settings()` is what `fmatch match` runs with. Each field's comment says what it is and, after
the semicolon, the validation data it was chosen on: pairs of *training* shapes only, named by
these tags (docs/defaults.md and experiments/ have the tables):

    [refine-val]  bench/val_pairs/faust_train.txt and smal_train.txt: 10 FAUST_r and 10 SMAL_r
                  training pairs (bench/accuracy.py --val; docs/defaults.md)
    [tta-val]     the same pairs with the shipped and the human model on animals, and 14 pairs of
                  SMAL_r training shapes held out of a second animal model (docs/tta.md)
    [smal-train]  bench/val_pairs/smal_train.txt and smal_train_check.txt: 20 SMAL_r training
                  pairs (docs/pose.md)
    [parts-val]   60 cut and holed parts of FAUST_r and SMAL_r training shapes matched to their own
                  shape turned, another pose and other shapes (bench/partial_val.py; docs/partial.md)
    [conf-val]    the confidence model's fit (bench/confidence.py --split val --calibration ...; docs/confidence.md)
    [zoomout-val] bench/val_pairs/faust_zoomout.txt and faust_zoomout_check.txt: 10 and 60 FAUST_r
                  training pairs (docs/axiomatic.md)
    [boundary-val] 288 cut and holed parts of 20 FAUST_r and 16 SMAL_r training shapes (their longest
                  boundary loop 0.50 sqrt(area) or more) and the same shapes with 1-6 small holes
                  (0.22 at most) (docs/partial.md)
    [wind-val]    FAUST_r and SMAL_r training shapes are all wound outward (0.027 or more)
                  (geometry/orientation.py; docs/input.md)
    [kind-val]    FAUST_r and SMAL_r training shapes with their own subject left out, remade
                  (decimated, subdivided, anisotropic, non-uniform, noisy, turned), and SHREC'16's
                  TOSCA shapes and the CC0 body: 327 shapes (experiments/spectral_choice.py)
    [cost]        a bound on time or memory, not an accuracy choice

The CLI reads its defaults from here, `--set section.key=VALUE` and `--config FILE.toml`
override fields, and `--print-config` prints the effective tree (docs/cli.md lists every key).
This module is a leaf: it imports nothing of the package but errors.py, so any layer may read
its defaults.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field, fields

from .errors import UsageError


@dataclass
class RefineSettings:
    """The network map's refinement: ZoomOut with the features joined to the spectral embedding."""

    start: int = 40                # eigenfunctions ZoomOut starts from (0: feature nearest neighbours); [refine-val]
    step: int = 80                 # eigenfunctions added per iteration (40, 120, 200); [refine-val]
    feature_weight: float = 6.0    # the features' weight in the searches (0: plain ZoomOut); [refine-val]
    feature_axes: int = 32         # the features' principal axes joined to the embedding; [refine-val]
    both_ways: bool = True         # refine A -> B and B -> A from one averaged map (full pairs); [refine-val]
    transport: bool = True         # end the both-ways refinement with the entropic transport plan; [refine-val]
    transport_eps: float = 0.3     # the plan's entropy, times the median nearest squared distance; [zoomout-val]
    transport_iters: int = 30      # the plan's Sinkhorn iterations; [zoomout-val]
    max_targets: int = 20000       # a larger shape is searched from a subset and over its edges, one way; [cost]


@dataclass
class PoseSettings:
    """Coordinate-input (canonical-pose) models: coordinates in the map's searches (docs/pose.md).
    A deformation stage (modes, weight) moves A along the map by its displacement low-passed to
    that many eigenfunctions, then refines again with the coordinates at that weight."""

    coord_weight: float = 1.0      # the canonical-pose coordinates' weight in the searches; [tta-val], [parts-val]
    deform: bool = True            # the deformation refinement, full pairs up to refine.max_targets; [smal-train]
    deform_stages: list = field(default_factory=lambda: [[30, 128.0], [100, 256.0]])  # (modes, weight); [smal-train]
    stage_transport: bool = True   # the transport plan ends the refinement before each stage, not only the last; [smal-train]
    partial_deform: bool = False   # the deformation refinement for a partial A too; [parts-val]
    partial_any_up: bool = False   # a partial A's frames: any principal axis up, not only the second; [parts-val]


@dataclass
class TTASettings:
    """Test-time adaptation (docs/tta.md). `--tta auto`: a full pair's map of the trained weights
    at least `confident` is kept; a less confident one of a model in doubtful_models adapts
    doubtful_scope for doubtful_steps steps and, with `select`, the less distorted of the two
    maps is written; other models' doubtful maps are written as they are, with a warning. A part adapts where it is
    not placed on B, with partial_adapt. Without the confidence test (confident none) the first loss decides: below
    far_loss near_scope adapts up to max_steps, above it far_scope up to far_max_steps, each
    stopping where the loss stops falling (window, min_drop). `--tta N`: N steps of `scope`."""

    scope: str = "last"            # weights a fixed --tta N adapts: last (output layer, solver), head, all; [tta-val]
    sample: int = 1000             # vertices per shape in each step's loss; [tta-val]
    lr: float = 1e-3               # Adam's learning rate (the training's first); [tta-val]
    window: int = 3                # the plateau test's window (steps); [tta-val]
    min_drop: float = 0.02         # the plateau test's smallest relative fall of the loss; [tta-val]
    max_steps: int = 30            # step budget with near_scope; [tta-val]
    far_loss: float = 670.0        # first loss above which far_scope adapts; [tta-val]
    far_scope: str = "head"        # scope far from training (the last block, output layer, solver); [tta-val]
    far_max_steps: int = 60        # step budget with far_scope; [tta-val]
    near_scope: str = "last"       # scope near training; [tta-val]
    confident: float | None = 0.5  # a full pair's map this confident is kept unadapted (none: no test); [tta-val]
    doubtful_steps: int = 15       # doubtful_scope steps after a map below `confident` (0: keep it, warn); [tta-val], [cost]
    doubtful_scope: str = "all"    # the weights a doubtful map adapts; [tta-val]
    doubtful_models: list = field(default_factory=lambda: ["faust"])  # adapt their doubtful maps; [tta-val], [cost]
    select: bool = True            # after a doubtful map keep the less distorted of the two; [tta-val]
    partial_adapt: bool = False    # a part not placed on B adapts (false: written as it is); [posed-parts-val]


@dataclass
class PartialSettings:
    """A partial A (docs/partial.md): detection, rigid placement on B, the anchored map."""

    area_ratio: float = 0.9        # an open A under this share of B's area is partial; [refine-val] cuts
    min_boundary: float = 0.35     # open: its longest boundary loop at least this times sqrt(area); [boundary-val]
    inward_volume: float = 0.002   # a whole shape's faces reversed where volume / area^1.5 is below minus this; [wind-val]
    rigid: bool = True             # register A rigidly onto B; [parts-val]
    rigid_residual: float = 1.3    # the fit is trusted below this residual (B's vertex spacings); [parts-val]
    rigid_weight: float = 256.0    # then the placed coordinates' weight in the searches; [parts-val]
    rigid_enough: float = 0.5      # below this residual from the map's starts no rotations are tried; [parts-val]
    rigid_positions: int = 16      # then the cube's 24 turns at this many places over B (0: not); [parts-val]
    rigid_rounds: list = field(default_factory=lambda: [[200, 10, 24], [400, 20, 4], [2000, 50, 1]])  # ICP; [cost]
    anchored: bool = True          # where A is not placed: its largest piece placed, the rest by anchors; [parts-val]
    anchored_keep: float = 0.5     # the piece's fit trimmed to this share of A; [parts-val]
    anchored_share: float = 0.4    # the piece's fit scored by this quantile of its distances; [parts-val]
    anchored_positions: int = 16   # the piece searched again from this many places over B (0: not); [parts-val]
    anchored_distortion: float = 1.0   # kept where its distortion is under this times the network map's; [posed-parts-val]
    anchored_orientation: float = 0.5  # ... and under this share of A turns over; [posed-parts-val]
    anchored_spread: int = 32      # a kept map matched again from this many anchors over all of A (0: not); [parts-val]
    anchored_confidence: bool = True  # ... then kept at a partial confidence >= the network map's; [posed-parts-val]
    anchored_zoom: list = field(default_factory=lambda: [20, 100])  # then one-way ZoomOut from/to; [parts-val]
    anchors: int = 16              # anchors on the placed piece; [parts-val]
    piece_distance: float = 1.0    # a point within this many B spacings of B belongs to the piece; [parts-val]
    anchor_distance: float = 0.5   # anchors preferred among the piece's points closer than this; [parts-val]
    distortion_sources: int = 48   # farthest points of A the geodesic distortion is measured from; [parts-val]
    consistency_samples: int = 300  # points of A tested for mutual-distance agreement; [parts-val]
    consistency_budget: float = 6e6  # fewer on large shapes: samples x (n_a + n_b) at most; [cost]
    consistency_min: int = 50      # no spread pass below this many samples; [cost]
    consistency_tolerance: float = 0.1  # agreement: distances within this share of A's mean distance; [parts-val]
    graph_neighbours: int = 8      # a point cloud's graph joins each point to this many nearest; [parts-val]


@dataclass
class ConfidenceSettings:
    """The map's confidence: a logistic model of four residuals (docs/confidence.md)."""

    low: float = 0.5               # `fmatch match` warns below this, and --tta auto adapts; [tta-val]
    good_error: float = 5.0        # the model's "good map": mean geodesic error x100 below this; [conf-val]
    k_ortho: int = 50              # eigenfunctions of the orthogonality residual; [conf-val]
    intercept: float = -10.617     # the logistic model's intercept; [conf-val]
    weights: dict = field(default_factory=lambda: dict(
        orthogonality=-1.811, area=-2.237, bijectivity=-0.304, orientation=-0.875))  # one per residual; [conf-val]
    offsets: dict = field(default_factory=lambda: dict(
        smal=2.809, zoomout=-1.243))  # added for the maps of these models (others: 0); [conf-val]
    floors: dict = field(default_factory=lambda: dict(
        orthogonality=1e-2, area=1e-2, bijectivity=1e-3, orientation=1e-3))  # log(residual + floor); [conf-val]
    typical: dict = field(default_factory=lambda: dict(
        orthogonality=0.3, area=0.2, bijectivity=0.01, orientation=0.01))  # for a missing residual; [conf-val]
    partial: dict = field(default_factory=lambda: dict(  # a partial A's map (partial_score); [posed-parts-val]
        intercept=-9.092, weights=dict(slanted=-3.807, excess=-2.606, orientation=-0.63, distortion=-0.654),
        offsets=dict(smal_partial=-0.205), floors=dict(slanted=1e-2, excess=1e-2, orientation=1e-3, distortion=1e-2),
        typical=dict(slanted=0.35, excess=0.35, orientation=0.03, distortion=0.08)))


@dataclass
class CoverageSettings:
    """The region of B a partial A covers (docs/partial.md)."""

    factor: float = 2.5            # B's vertices within this many spacings of an image; [parts-val] (bench/coverage.py)
    min_piece: float = 0.05        # covered pieces under this share of the region are dropped; [parts-val]


@dataclass
class ModelChoiceSettings:
    """`--model auto`: for two whole shapes the shipped model whose training shapes have the
    nearest Laplacian spectra; for a partial A the partial form of the model nearest B's
    spectrum, or (partial_by_template false) the one with the lowest unsupervised loss on the
    pair (docs/model-choice.md)."""

    eigenvalues: int = 10          # eigenvalues in the spectral signature (10, 20, 30, 40, 60); [kind-val]
    sample: int = 1000             # vertices per shape in the loss (a partial A, a model's frames); [tta-val]
    partial_by_template: bool = True   # a partial A: the model of B's spectrum, not the lowest loss; [posed-parts-val]


@dataclass
class AxiomaticSettings:
    """`--method zoomout`: WKS, the BCICP energy solved from several starts, ZoomOut (docs/axiomatic.md)."""

    k0: int = 30                   # size of a solved map; [zoomout-val]
    descriptors: int = 100         # WKS energies computed; [zoomout-val]
    descriptor_step: int = 5       # every this-th kept; [zoomout-val]
    wks_eigenpairs: int = 50       # eigenpairs the descriptors are built from; [zoomout-val]
    weights: list = field(default_factory=lambda: [1.0, 1e-2, 1e-1, 1.0])  # the energy's four terms; [zoomout-val]
    mask: str = "resolvent"        # the Laplacian commutativity's penalty; [zoomout-val]
    lbfgs_iters: int = 300         # L-BFGS iterations per start; [cost]
    wide_eigenpairs: int = 128     # the wide energy's WKS eigenpairs; [zoomout-val]
    wide_step: int = 2             # every this-th of its energies kept; [zoomout-val]
    wide_weights: list = field(default_factory=lambda: [1.0, 0.1, 1.0, 1.0])  # the wide energy's terms; [zoomout-val]
    start_sizes: list = field(default_factory=lambda: [20, 25, 30, 35])  # sizes k0 of the starts; [zoomout-val]
    start_weights: dict = field(default_factory=lambda: dict(
        orthogonality=1.0, area=1.0, bijectivity=1.0, orientation=0.25))  # ranking a pair's starts; [zoomout-val]
    stop_score: float = 9.4        # the starts stop at the first, from min_starts on, scoring this; [zoomout-val]
    min_starts: int = 2            # starts always tried; [zoomout-val]
    k_final: int = 200             # ZoomOut's last size; [zoomout-val]
    zoom_step: int = 5             # eigenfunctions added per ZoomOut iteration; [zoomout-val]
    samples: int = 1000            # farthest-point samples per shape for ZoomOut's smaller sizes; [cost]
    rezoom_start: int = 50         # the kept map's Sinkhorn ZoomOut from this many eigenfunctions; [zoomout-val]
    rezoom_step: int = 20          # ... this many more each iteration; [zoomout-val]


@dataclass
class Settings:
    """The whole tree; `Settings()` is the default of `fmatch match`."""

    refine: RefineSettings = field(default_factory=RefineSettings)
    pose: PoseSettings = field(default_factory=PoseSettings)
    tta: TTASettings = field(default_factory=TTASettings)
    partial: PartialSettings = field(default_factory=PartialSettings)
    confidence: ConfidenceSettings = field(default_factory=ConfidenceSettings)
    coverage: CoverageSettings = field(default_factory=CoverageSettings)
    model_choice: ModelChoiceSettings = field(default_factory=ModelChoiceSettings)
    axiomatic: AxiomaticSettings = field(default_factory=AxiomaticSettings)

    def replace(self, **values) -> "Settings":
        """A copy with dotted keys replaced: replace(**{"refine.start": 20})."""
        return with_values(self, values)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_toml(self, comments: bool = False) -> str:
        """The tree as TOML, one table per section (a None value as "none"); with comments,
        each field's comment from this file above it."""
        notes = field_comments() if comments else {}
        lines = []
        for sec in fields(self):
            lines.append(f"[{sec.name}]")
            for f in fields(getattr(self, sec.name)):
                value = getattr(getattr(self, sec.name), f.name)
                if f"{sec.name}.{f.name}" in notes:
                    lines.append(f"# {notes[f'{sec.name}.{f.name}']}")
                lines.append(f'{f.name} = "none"' if value is None else f"{f.name} = {_toml_value(value)}")
            lines.append("")
        return "\n".join(lines)


DEFAULTS = Settings()
SECTIONS = {f.name: f.type for f in fields(Settings)}


def field_comments() -> dict:
    """{dotted key: the comment beside its field in this file} (what it is, where it was chosen)."""
    import inspect
    import io
    import tokenize

    owner = {cls.__name__: name for name, cls in ((f.name, type(getattr(DEFAULTS, f.name))) for f in fields(Settings))}
    out, section, name, depth = {}, None, None, 0
    for tok in tokenize.generate_tokens(io.StringIO(inspect.getsource(inspect.getmodule(Settings))).readline):
        if tok.type == tokenize.NAME and tok.start[1] == 0:
            section = None
        if tok.type == tokenize.NAME and tok.string in owner and tok.start[1] == 6:
            section = owner[tok.string]
        elif section and tok.type == tokenize.NAME and tok.start[1] == 4 and depth == 0:
            name = tok.string
        elif tok.type == tokenize.OP and tok.string in "([{":
            depth += 1
        elif tok.type == tokenize.OP and tok.string in ")]}":
            depth -= 1
        elif tok.type == tokenize.COMMENT and section and name:
            out.setdefault(f"{section}.{name}", tok.string.lstrip("# ").strip())
        elif tok.type == tokenize.NEWLINE:
            name = None
    return out


def markdown_tables(settings: "Settings | None" = None) -> str:
    """docs/cli.md's tables of every key: its default and its comment."""
    settings, notes, out = settings or DEFAULTS, field_comments(), []
    for sec in fields(settings):
        obj = getattr(settings, sec.name)
        out += [f"### `[{sec.name}]`", "", " ".join(type(obj).__doc__.split()), "",
                "| key | default | what it is; where it was chosen |", "|---|---|---|"]
        for f in fields(obj):
            value = getattr(obj, f.name)
            note = notes.get(f"{sec.name}.{f.name}", "").replace("|", "/")
            out.append(f"| `{sec.name}.{f.name}` | `{'none' if value is None else _toml_value(value)}` | {note} |")
        out.append("")
    return "\n".join(out)


def keys(settings: Settings = DEFAULTS) -> list[str]:
    """Every dotted key, 'section.field'."""
    return [f"{s.name}.{f.name}" for s in fields(settings) for f in fields(getattr(settings, s.name))]


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + " }"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, str):
        return json.dumps(value)
    return repr(value)


def _coerce(key: str, old, value):
    """value (parsed) checked against the type of the field's default `old`."""
    if isinstance(old, bool):
        if isinstance(value, bool):
            return value
    elif isinstance(old, int) and not isinstance(old, bool):
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif isinstance(old, float):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif isinstance(old, str):
        if isinstance(value, str):
            return value
    elif isinstance(old, (list, dict)):
        if isinstance(value, type(old)):
            return value
    kind = {"bool": "boolean (true/false)", "int": "whole number", "float": "number", "str": "string",
            "list": "list", "dict": "table"}[type(old).__name__]
    raise UsageError(f"setting {key}: {value!r} is not a {kind}")


def parse_value(text: str):
    """A --set value: a TOML value (1, 0.5, true, [20, 100], "all"), a bare word as a string,
    'none' as None."""
    if text.strip().lower() in ("none", "null"):
        return None
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        tomllib = None
    if tomllib is not None:
        try:
            return tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            return text
    try:
        return json.loads(text.replace("'", '"'))
    except ValueError:
        return text


def with_values(settings: Settings, values: dict) -> Settings:
    """A copy of settings with the dotted keys of `values` replaced, each checked: an unknown
    key or a value of another type is a UsageError."""
    out = dataclasses.replace(settings, **{s.name: dataclasses.replace(getattr(settings, s.name))
                                            for s in fields(settings)})
    for key, value in values.items():
        section, _, name = key.partition(".")
        sec = getattr(out, section, None) if section in SECTIONS else None
        if sec is None or name not in {f.name for f in fields(sec)}:
            known = ", ".join(SECTIONS) if sec is None else ", ".join(f.name for f in fields(sec))
            raise UsageError(f"unknown setting '{key}' ({'sections' if sec is None else section}: {known})")
        default = getattr(getattr(DEFAULTS, section), name)
        if isinstance(value, str) and value.lower() == "none":  # TOML has no null
            value = None
        if value is None:
            if "None" not in str(next(f.type for f in fields(sec) if f.name == name)):
                raise UsageError(f"setting {key}: 'none' is not allowed")
            setattr(sec, name, None)
            continue
        setattr(sec, name, _coerce(key, default, value))
    return out


def parse_assignments(items) -> dict:
    """--set KEY=VALUE items -> {key: value}."""
    out = {}
    for item in items:
        key, eq, text = item.partition("=")
        if not eq or not key.strip():
            raise UsageError(f"--set {item}: expected SECTION.KEY=VALUE (fmatch match --print-config lists them)")
        out[key.strip()] = parse_value(text.strip())
    return out


def read_config(path: str) -> dict:
    """A TOML file of [section] tables -> {dotted key: value}."""
    from .errors import InputError

    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        raise UsageError("--config needs Python 3.11 or newer (tomllib); use --set KEY=VALUE") from None
    try:
        with open(path, "rb") as fh:
            tree = tomllib.load(fh)
    except OSError as exc:
        raise InputError(f"--config {path}: cannot read ({exc.strerror or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"--config {path}: not valid TOML ({exc})") from None
    out = {}
    for section, table in tree.items():
        if not isinstance(table, dict):
            raise UsageError(f"--config {path}: '{section}' must be a [section] table")
        out.update({f"{section}.{k}": v for k, v in table.items()})
    return out


def usage_conflicts(settings: Settings, given: set, method: str = "network", tta="auto") -> list[str]:
    """Why the settings the user gave (`given`: dotted keys) cannot take effect together with
    the method and TTA (messages; empty when they can). Coordinate settings on a model without
    coordinates are checked where the model is known (cli._check_pose_keys)."""
    problems = []
    sections = lambda *names: sorted(k for k in given if k.split(".")[0] in names)
    if method == "zoomout":
        unused = [k for k in sections("refine", "pose", "tta", "model_choice") if k != "refine.max_targets"]
        if unused:
            problems.append(f"{', '.join(unused)}: not used by --method zoomout (no network)")
    else:
        if sections("axiomatic"):
            problems.append(f"{', '.join(sections('axiomatic'))}: used only by --method zoomout")
        rule = sorted(k for k in sections("tta") if k not in ("tta.scope", "tta.sample", "tta.lr"))
        if tta == "auto" and "tta.scope" in given:
            problems.append("tta.scope: the scope of a fixed --tta N; --tta auto chooses its own (tta.near_scope, "
                            "tta.far_scope)")
        if tta != "auto" and rule:
            problems.append(f"{', '.join(rule)}: settings of --tta auto's rule, not used with --tta {tta}")
        if tta == 0 and {"tta.scope", "tta.sample", "tta.lr"} & given:
            problems.append("tta settings: --tta 0 adapts nothing")
        if "refine.transport" in given and not settings.refine.both_ways:
            problems.append("refine.transport: ends the both-ways refinement, which refine.both_ways=false turns off")
        if settings.refine.start == 0:
            unused = [k for k in sections("refine") if k not in ("refine.start", "refine.max_targets")]
            if unused:
                problems.append(f"{', '.join(unused)}: settings of the refinement, which refine.start=0 turns off")
        if "pose.deform_stages" in given and not settings.pose.deform:
            problems.append("pose.deform_stages: the deformation refinement is off (pose.deform=false)")
    if not settings.partial.rigid:
        unused = [k for k in sections("partial") if k.startswith(("partial.rigid_", "partial.anchor"))]
        if unused:
            problems.append(f"{', '.join(unused)}: settings of the rigid placement and anchored map, which "
                            "partial.rigid=false turns off")
    elif not settings.partial.anchored:
        unused = [k for k in sections("partial") if k.startswith("partial.anchored_")]
        if unused:
            problems.append(f"{', '.join(unused)}: settings of the anchored map, which partial.anchored=false "
                            "turns off")
    return problems
