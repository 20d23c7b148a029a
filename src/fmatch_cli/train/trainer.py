"""Unsupervised training: random pairs, Adam with cosine decay, atomic checkpoints, exact resume.

Partial shapes (cfg.partial > 0): a pool of cfg.partial_variants partial shapes of each training
shape (partial_shapes.py: plane cuts and geodesic holes, alternately) is made once at the start
from the seed, through the spectral cache like any mesh. At each step, with probability
cfg.partial (its own seeded stream), the pair (X, Y) of shapes i, j becomes (X, Y') with Y' a
random pool shape of j: X = the full shape i, Y' = the part, which is the Y side of
pair_loss(..., partial_y=partial_diag(k, area(Y') / area(Y))), as `match` adapts a partial A to
a full B (X = B, Y = A): C_xy, from the full shape's coefficients to the part's, is asked for
C_xy^T C_xy = diag(1 on the first k * area ratio, 0 beyond), and bijectivity on that block only.

Remeshed shapes (cfg.remesh > 0): a pool of cfg.remesh_variants remeshings of each training
shape (train/remesh.py `remade`: decimated, anisotropic, subdivided, denser on one side or
noisy, REMESH_RANGE x its vertex count) is made the same way, through the spectral stage of whole
shapes. A step that does not take a part takes, with probability cfg.remesh (its own seeded
stream), a random pool copy of j as Y: a whole shape like j with another discretisation, so the
loss is the full pairs' (the unsupervised loss needs no correspondence to j's vertices).
"""
from __future__ import annotations

import json
import os
import time
import warnings
import zlib
from dataclasses import dataclass, field

import numpy as np
import torch

from ..errors import CheckpointError, FmatchError, InputError
from ..geometry.pose import posed, training_frame, uses_pose
from ..io.mesh import find_meshes
from ..nn.checkpoint import read_checkpoint, save_checkpoint
from ..nn.diffusion_net import ShapeOps
from ..nn.losses import DEFAULT_WEIGHTS, pair_loss, partial_diag, sample_shape
from ..nn.model import FMatchModel
from ..spectral.preprocess import load_shape
from .partial_shapes import HOLES_COUNT


@dataclass
class TrainConfig:
    steps: int = 5000
    lr: float = 1e-3
    lr_min: float = 1e-4
    k: int = 200
    sample: int = 800
    input_type: str = "wks"
    seed: int = 0
    weights: dict = field(default_factory=lambda: dict(DEFAULT_WEIGHTS))
    checkpoint_every: float = 300.0
    augment: bool = True
    bf16: bool = False  # the network's linear layers in bfloat16 autocast (see bf16_supported)
    partial: float = 0.0  # share of the steps whose Y is a partial shape (module docstring)
    partial_variants: int = 4  # partial shapes per training shape in the pool
    partial_min_area: float | None = None  # smallest area share of a part (partial_shapes.partial_shape)
    partial_holes: tuple = HOLES_COUNT  # (fewest, most) holes of a holed part (partial_shapes.partial_shape)
    remesh: float = 0.0  # share of the other steps whose Y is a remeshed copy (module docstring)
    remesh_variants: int = 4  # remeshed copies per training shape in the pool
    model: dict = field(default_factory=dict)  # FMatchModel keyword arguments (width, ...)


def select_device(device: str = "auto") -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise FmatchError("--device cuda: no CUDA device is available")
    return torch.device(device)


def find_split(data: str) -> str | None:
    """The data set's own training split: DATA/train.txt (or, for DATA = a data set's off/
    folder, the train.txt beside it), or None."""
    parent = os.path.dirname(os.path.abspath(data))
    for d in (data, parent if os.path.basename(os.path.abspath(data)) == "off" else None):
        if d and os.path.isfile(os.path.join(d, "train.txt")):
            return os.path.join(d, "train.txt")
    return None


def training_files(data: str, split: str | None = None) -> list[str]:
    """Mesh files of a training set: a folder (or its off/ subfolder), optionally filtered by a
    split file listing one shape name (file stem) per line. A name of the split without a mesh
    is a warning."""
    import warnings

    from ..io.map_files import read_text

    root = os.path.join(data, "off") if os.path.isdir(os.path.join(data, "off")) else data
    if not os.path.isdir(root):
        raise InputError(f"{data}: not a folder of meshes")
    files = find_meshes([root])
    if split:
        names = {ln.strip() for ln in read_text(split).splitlines() if ln.strip() and not ln.startswith("#")}
        files = [f for f in files if os.path.splitext(os.path.basename(f))[0] in names]
        missing = len(names) - len({os.path.splitext(os.path.basename(f))[0] for f in files})
        if missing:
            warnings.warn(f"{split}: {missing} of its {len(names)} names have no mesh in {root}")
    if len(files) < 2:
        raise InputError(f"{data}: need at least 2 training meshes, found {len(files)}")
    return files


def bf16_supported(device: torch.device) -> bool:
    """Whether bfloat16 autocast has fast kernels here: a CUDA device that supports it, or a
    CPU with AVX-512-bf16 or AMX."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())


def pair_step_loss(model: FMatchModel, ops_x: ShapeOps, ops_y: ShapeOps, sample: int, generator,
                   weights=None, augment=False, bf16: bool = False, partial_y=None):
    """Features, both functional maps and the sampled unsupervised loss of one pair.
    bf16: the network under bfloat16 autocast (its spectral and sparse parts stay float32);
    the solver and the losses always run in float32. partial_y: the diagonal target (k,) when
    Y is a partial shape of a full X (losses.pair_loss)."""
    with torch.autocast(ops_x.mass.device.type, dtype=torch.bfloat16, enabled=bf16):
        F_x = model.features(ops_x, augment=augment)
        F_y = model.features(ops_y, augment=augment)
    F_x, F_y = F_x.float(), F_y.float()
    C_xy, C_yx = model.fmaps(F_x, F_y, ops_x, ops_y)
    smp_x = sample_shape(ops_x, sample, generator)
    smp_y = sample_shape(ops_y, sample, generator)
    return pair_loss(F_x, F_y, C_xy, C_yx, smp_x, smp_y, weights=weights, ops_x=ops_x, ops_y=ops_y,
                     partial_y=partial_y)


POOL_STREAM, PARTIAL_STREAM = 1, 2  # seed words of the partial pool's shapes and of the per-step choice
REMESH_POOL_STREAM, REMESH_STREAM = 3, 4  # the same for the remeshed pool
REMESH_RANGE = np.array([0.6, 4.0])  # vertex counts of remade shapes over their shape's: 3k-20k for 5k


@dataclass
class PartialShape:
    """A shape of the partial pool: ops of the part, diag (k,) = partial_diag of its area_ratio
    (its area over its full shape's, in the files' units), kind 'cut' or 'holes'."""

    ops: ShapeOps
    diag: torch.Tensor
    area_ratio: float
    kind: str


def build_pool(meshes, names, variants: int, seed: int, stream: int, make, on_done=None,
               shard: tuple[int, int] | None = None) -> list:
    """[[make(mesh, name, v, rng)] for v in range(variants)] for each training mesh and its
    name, rng a Generator seeded by (seed, stream, the shape's name, v), so a shape's pool
    shapes do not depend on the other shapes. on_done(done, total) after each one.
    shard (rank, world): only make the ones of index % world == rank (the processes of a run
    share the work of filling the cache, then all read the whole pool); returns []."""
    pool, total = [], len(meshes) * variants
    for m, (mesh, name) in enumerate(zip(meshes, names)):
        made = []
        for v in range(variants):
            if shard is not None and (m * variants + v) % shard[1] != shard[0]:
                continue
            made.append(make(mesh, name, v, np.random.default_rng([seed, stream, zlib.crc32(name.encode()), v])))
            if on_done:
                on_done(m * variants + v + 1, total)
        pool.append(made)
    return [] if shard is not None else pool


def partial_pool(meshes, names, k: int, variants: int, seed: int, cache_dir=None, device="cpu",
                 on_done=None, shard: tuple[int, int] | None = None, min_area: float | None = None,
                 n_holes=HOLES_COUNT) -> list:
    """[[PartialShape] * variants] for each training mesh (validated Mesh) and its name
    (build_pool): even variants plane cuts, odd ones geodesic holes (partial_shapes.partial_shape);
    their spectra go through the cache (keyed by content), so a later run with the same seed
    reads them back. min_area: the smallest share of its shape's area a part keeps; n_holes:
    (fewest, most) holes of a holed part."""
    from ..io.mesh import validate
    from ..matching.partial import mesh_area
    from ..spectral.cache import SpectralCache
    from .partial_shapes import partial_shape

    cache = SpectralCache(cache_dir)

    def make(mesh, name, v, rng):
        try:
            kept, faces, kind = partial_shape(mesh.vertices, mesh.faces, rng, v, min_area, tuple(n_holes))
        except InputError as exc:
            raise InputError(f"{name}: {exc}") from None
        part = validate(f"{name} ({kind} {v})", mesh.vertices[kept], faces, min_vertices=k + 1)
        ratio = mesh_area(part) / mesh_area(mesh)
        spectrum = cache.get(part, k)
        if shard is None:
            ops = ShapeOps.from_shape(spectrum, device).at_area(min(ratio, 1.0))  # at the full scale
            return PartialShape(ops, partial_diag(k, ratio).to(device), ratio, kind)

    return build_pool(meshes, names, variants, seed, POOL_STREAM, make, on_done, shard)


@dataclass
class RemadeShape:
    """A shape of the remeshed pool: ops of a remeshing of a training shape (a whole shape at
    unit area, like it), way as remesh.remade names it, n_vertices its vertex count."""

    ops: ShapeOps
    way: str
    n_vertices: int


def remesh_pool(meshes, names, k: int, variants: int, seed: int, cache_dir=None, device="cpu",
                on_done=None, shard: tuple[int, int] | None = None) -> list:
    """[[RemadeShape] * variants] for each training mesh (validated Mesh) and its name
    (build_pool): each a remesh.remade of the shape with REMESH_RANGE x its vertex
    count (at least 1.05 (k + 1)), through the spectral stage of whole shapes and its cache
    (spectral.preprocess.load_shape)."""
    from .remesh import remade

    def make(mesh, name, v, rng):
        targets = np.maximum(REMESH_RANGE * mesh.n_vertices, 1.05 * (k + 1))
        try:
            verts, faces, way = remade(mesh.vertices, mesh.faces, rng, targets)
        except InputError as exc:
            raise InputError(f"{name}: {exc}") from None
        made, spectrum, _ = load_shape((verts, faces), k, cache_dir, name=f"{name} ({way} {v})")
        if shard is None:
            return RemadeShape(ShapeOps.from_shape(spectrum, device), way, made.n_vertices)

    return build_pool(meshes, names, variants, seed, REMESH_POOL_STREAM, make, on_done, shard)


def _lr_lambda(cfg: TrainConfig):
    ratio = cfg.lr_min / cfg.lr

    def f(step):
        t = min(step / max(cfg.steps, 1), 1.0)
        return float(ratio + (1 - ratio) * 0.5 * (1 + np.cos(np.pi * t)))  # float: weights_only-safe

    return f


class Validator:
    """Mean geodesic error x100 (no TTA) of a model on pairs with ground truth.

    pairs: [(mesh_a, mesh_b, gt_a, gt_b)] paths; gt files are vertex lists (.vts 1-based).
    """

    def __init__(self, pairs, k: int, cache_dir=None, device="cpu"):
        from ..evaluate import GeodesicDistances
        from ..io.map_files import read_vertex_list
        from ..io.mesh import load_mesh

        self.items, geo, ops = [], {}, {}
        for a, b, ga, gb in pairs:
            for p in (a, b):
                if p not in ops:
                    mesh, shape, _ = load_shape(p, k, cache_dir)
                    ops[p] = (mesh, ShapeOps.from_shape(shape, device))
            if b not in geo:
                mb = load_mesh(b)
                geo[b] = GeodesicDistances(mb.vertices[mb.to_cleaned], mb.kept[mb.faces])
            self.items.append((ops[a], ops[b], read_vertex_list(ga), read_vertex_list(gb), geo[b]))

    def __call__(self, model) -> float:
        return float(np.mean(self.errors(model)))

    def errors(self, model) -> list[float]:
        """Each pair's mean geodesic error x100, in the order of the pairs."""
        from ..evaluate import geodesic_errors
        from ..fmaps.maps import to_original
        from ..matching.network_map import coord_weight_for, network_p2p

        model.eval()
        errs = []
        coord = coord_weight_for(model)  # as fmatch match makes a full pair's map
        with torch.no_grad():
            for (ma, oa), (mb, ob), ga, gb, geo in self.items:
                if uses_pose(model):  # validation shapes are training shapes: upright
                    oa, ob = (posed(o, training_frame(o.xyz, o.mass)) for o in (oa, ob))
                p2p = network_p2p(model.features(oa), model.features(ob), oa, ob, mb.faces, faces_a=ma.faces,
                                  coord_weight=coord)[0]
                p2p = to_original(p2p.cpu().numpy(), ma, mb)
                errs.append(float(geodesic_errors(None, None, p2p, ga, gb, geo=geo).mean() * 100))
        model.train()
        return errs


def validation_pairs(data: str, pairs_file: str) -> list:
    """'A B' names -> (DATA/off/A.off, DATA/off/B.off, DATA/corres/A.vts, DATA/corres/B.vts)."""
    from ..io.map_files import read_pairs

    out = []
    for a, b in read_pairs(pairs_file):
        out.append(tuple(os.path.join(data, sub, n + ext) for sub, n, ext in
                         (("off", a, ".off"), ("off", b, ".off"), ("corres", a, ".vts"), ("corres", b, ".vts"))))
    return out


class Trainer:
    """Holds model, optimiser, schedule and RNGs; `run()` trains to cfg.steps."""

    def __init__(self, files, cfg: TrainConfig, out: str, cache_dir=None, device="cpu",
                 resume: bool = False, on_step=None, log=print, validator=None, val_every: int = 500,
                 init: str | None = None, on_pool=None):
        self.cfg, self.out, self.device, self.on_step, self.log = cfg, out, torch.device(device), on_step, log
        self.validator, self.val_every, self.val_history = validator, val_every, []
        self.names = [os.path.splitext(os.path.basename(f))[0] for f in files]
        self.ops, meshes = [], []
        for f in files:
            mesh, shape, _ = load_shape(f, cfg.k, cache_dir)
            meshes.append(mesh)
            self.ops.append(ShapeOps.from_shape(shape, self.device))
        self.pool, self.remade = [], []  # partial shapes and remeshed copies of each training shape
        progress = self._pool_progress(on_pool)
        if cfg.partial > 0 or cfg.remesh > 0:
            self._fill_pool_cache(meshes, cache_dir, progress)
        if cfg.partial > 0:
            self.pool = partial_pool(meshes, self.names, cfg.k, cfg.partial_variants, cfg.seed, cache_dir,
                                     self.device, progress[0], min_area=cfg.partial_min_area,
                                     n_holes=cfg.partial_holes)
            self.log(self._pool_summary())
        if cfg.remesh > 0:
            self.remade = remesh_pool(meshes, self.names, cfg.k, cfg.remesh_variants, cfg.seed, cache_dir,
                                      self.device, progress[1])
            self.log(self._remade_summary())
        torch.manual_seed(cfg.seed)  # before the model: its initial weights depend on the seed only
        self.model = FMatchModel(input_type=cfg.input_type, **cfg.model).to(self.device)
        if uses_pose(self.model):  # each training shape, remeshed copy and part in its upright principal-axis frame
            self.ops = [posed(o, training_frame(o.xyz, o.mass)) for o in self.ops]
            for r in (r for copies in self.remade for r in copies):
                r.ops = posed(r.ops, training_frame(r.ops.xyz, r.ops.mass))
            for p in (p for parts in self.pool for p in parts):
                p.ops = posed(p.ops, training_frame(p.ops.xyz, p.ops.mass, any_up=True))
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.lr)
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, _lr_lambda(cfg))
        self.rng = np.random.default_rng(cfg.seed)  # the pair stream
        self.gen = torch.Generator().manual_seed(cfg.seed)  # the vertex samples
        self.partial_rng = np.random.default_rng([cfg.seed, PARTIAL_STREAM])  # which steps take a part
        self.remesh_rng = np.random.default_rng([cfg.seed, REMESH_STREAM])  # which steps take a remeshed copy
        self.step = 0
        self.elapsed = 0.0
        self.stop = []  # signals received; the run ends after the current step
        if resume and os.path.exists(out):
            self._resume()
        elif init:
            self._init_from(init)

    def _init_from(self, path: str):
        """Start from the weights (and learned lambda, gamma) of a checkpoint; the optimiser,
        schedule and step count start afresh (fine-tuning)."""
        from ..nn.checkpoint import load_model

        model, _ = load_model(path, self.device)
        if model.config != self.model.config:
            raise CheckpointError(f"{path}: --init checkpoint has another architecture "
                                  f"({model.config['input_type']} input, width {model.config['width']}) "
                                  "than this training run")
        self.model.load_state_dict(model.state_dict())
        self.log(f"initialised from the weights of {path}")

    def _resume(self):
        obj = read_checkpoint(self.out)
        st = obj.get("train_state")
        if st is None:
            raise CheckpointError(f"{self.out}: checkpoint has no training state to resume from")
        try:
            self.model.load_state_dict(obj["model"])
            self.opt.load_state_dict(st["optimizer"])
            self.sched.load_state_dict(st["scheduler"])
            self.rng.bit_generator.state = json.loads(st["numpy_rng"])
            if self.cfg.partial > 0:
                self.partial_rng.bit_generator.state = json.loads(st["partial_rng"])
            if self.cfg.remesh > 0:
                self.remesh_rng.bit_generator.state = json.loads(st["remesh_rng"])
            self._check_pool_options(obj["config"].get("train", {}))
            self._set_rank_state(st)
            self.step = int(st["step"])
            self.elapsed = float(st["elapsed"])
            # earlier validations: a resumed run keeps OUT.best.pt unless it really improves
            self.val_history = [(int(a), float(e)) for a, e in obj["config"].get("train", {}).get("validation", [])]
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            msg = " ".join(str(exc).split()) or type(exc).__name__  # all lines: torch's first one says little
            msg = f"missing {exc}" if isinstance(exc, KeyError) else msg[:160]
            raise CheckpointError(f"{self.out}: cannot resume from this checkpoint ({msg}); was it written "
                                  "with other training options?") from None
        self.log(f"resumed from {self.out} at step {self.step}")

    def _fill_pool_cache(self, meshes, cache_dir, on_done):
        """Compute the pools' spectra ahead of partial_pool and remesh_pool (a no-op in one
        process); on_done: the two pools' progress callbacks (_pool_progress)."""

    def _pool_progress(self, on_pool):
        """(partial, remeshed) progress callbacks that report both pools to on_pool(done, total)
        as one count, the partial shapes first; (None, None) without on_pool."""
        if on_pool is None:
            return None, None
        cfg = self.cfg
        parts = len(self.names) * cfg.partial_variants if cfg.partial > 0 else 0
        total = parts + (len(self.names) * cfg.remesh_variants if cfg.remesh > 0 else 0)
        return (lambda done, _: on_pool(done, total)), (lambda done, _: on_pool(parts + done, total))

    def _check_pool_options(self, saved: dict):
        """Warn when the checkpoint was trained with other partial or remeshing options."""
        cfg = self.cfg
        area = lambda a: "" if a is None else f" --partial-min-area {a:g}"
        holes = lambda h: "" if tuple(h) == HOLES_COUNT else f" --partial-holes {h[0]}-{h[1]}"
        options = lambda p, pv, a, h, r, rv: (f"--partial {p:g} --partial-variants {pv}{area(a)}{holes(h)}",
                                              f"--remesh {r:g} --remesh-variants {rv}")
        was = options(float(saved.get("partial", 0.0)), int(saved.get("partial_variants", cfg.partial_variants)),
                      saved.get("partial_min_area"), saved.get("partial_holes", HOLES_COUNT),
                      float(saved.get("remesh", 0.0)), int(saved.get("remesh_variants", cfg.remesh_variants)))
        now = options(cfg.partial, cfg.partial_variants, cfg.partial_min_area, cfg.partial_holes, cfg.remesh,
                      cfg.remesh_variants)
        for w, n in zip(was, now):
            if w != n:
                warnings.warn(f"{self.out} was trained with {w}; it continues with {n}")

    def _pool_summary(self) -> str:
        parts = [p for ps in self.pool for p in ps]
        ratios = [p.area_ratio for p in parts]
        cuts = sum(p.kind == "cut" for p in parts)
        return (f"partial shapes: {len(parts)} in the pool ({cuts} plane cuts, {len(parts) - cuts} with holes, "
                f"{min(ratios) * 100:.0f}-{max(ratios):.0%} of the area) for {self.cfg.partial:.0%} of the pairs")

    def _remade_summary(self) -> str:
        copies = [r for rs in self.remade for r in rs]
        ways = {w: sum(r.way == w for r in copies) for w in dict.fromkeys(r.way for r in copies)}
        counts = [r.n_vertices for r in copies]
        share = self.cfg.remesh * (1 - self.cfg.partial)
        return (f"remeshed shapes: {len(copies)} in the pool ({', '.join(f'{w} {n}' for w, n in ways.items())}; "
                f"{min(counts)}-{max(counts)} vertices) for {share:.0%} of the pairs")

    @property
    def best_path(self) -> str:
        """Where the checkpoint with the lowest validation error so far is kept."""
        root, ext = os.path.splitext(self.out)
        return f"{root}.best{ext or '.pt'}"

    def _rank_state(self) -> dict:
        """This process's random state besides the pair stream (vertex samples, augmentation)."""
        st = dict(torch_gen=self.gen.get_state(), torch_rng=torch.get_rng_state())
        if self.device.type == "cuda":
            st["cuda_rng"] = torch.cuda.get_rng_state(self.device)
        return st

    def _set_rank_state(self, st: dict):
        self.gen.set_state(st["torch_gen"])
        torch.set_rng_state(st["torch_rng"])
        if self.device.type == "cuda" and "cuda_rng" in st:
            torch.cuda.set_rng_state(st["cuda_rng"], self.device)

    def _train_state(self) -> dict:
        st = dict(optimizer=self.opt.state_dict(), scheduler=self.sched.state_dict(),
                  numpy_rng=json.dumps(self.rng.bit_generator.state), step=self.step,
                  elapsed=self.elapsed, **self._rank_state())
        if self.cfg.partial > 0:
            st["partial_rng"] = json.dumps(self.partial_rng.bit_generator.state)
        if self.cfg.remesh > 0:
            st["remesh_rng"] = json.dumps(self.remesh_rng.bit_generator.state)
        return st

    def save(self, path: str | None = None):
        self._write(path, self._train_state())

    def _write(self, path: str | None, state: dict):
        extra = dict(train=dict(steps=self.step, target_steps=self.cfg.steps, shapes=len(self.names),
                                first_shapes=self.names[:3], sample=self.cfg.sample, lr=self.cfg.lr,
                                weights=self.cfg.weights, seed=self.cfg.seed, bf16=self.cfg.bf16,
                                partial=self.cfg.partial, partial_variants=self.cfg.partial_variants,
                                partial_min_area=self.cfg.partial_min_area,
                                partial_holes=list(self.cfg.partial_holes), remesh=self.cfg.remesh,
                                remesh_variants=self.cfg.remesh_variants, wall_seconds=round(self.elapsed, 1),
                                validation=self.val_history))
        save_checkpoint(path or self.out, self.model, self.cfg.k, extra=extra, train_state=state)

    def _pair(self) -> tuple[int, int]:
        """The next pair of training shapes from the pair stream."""
        i, j = self.rng.choice(len(self.ops), size=2, replace=False)
        return int(i), int(j)

    def _draw(self) -> tuple[int, int, tuple[str, int] | None]:
        """(i, j, y): the next pair from the pair stream and what takes Y's place: with
        probability cfg.partial (the partial stream) ('partial', v), the part v of j; else with
        probability cfg.remesh (the remeshing stream) ('remesh', v), the remeshed copy v of j;
        else None, the shape j. A stream is drawn from only when its probability is > 0."""
        i, j = self._pair()
        if self.cfg.partial > 0 and self.partial_rng.random() < self.cfg.partial:
            return i, j, ("partial", int(self.partial_rng.integers(len(self.pool[j]))))
        if self.cfg.remesh > 0 and self.remesh_rng.random() < self.cfg.remesh:
            return i, j, ("remesh", int(self.remesh_rng.integers(len(self.remade[j]))))
        return i, j, None

    def _loss(self, ops_x, ops_y, augment, partial_y=None):
        return pair_step_loss(self.model, ops_x, ops_y, self.cfg.sample, self.gen, self.cfg.weights,
                              augment=augment, bf16=self.cfg.bf16, partial_y=partial_y)

    def _control(self, save_due: bool) -> tuple[bool, bool]:
        """(stop, save now) after a step; one process decides alone."""
        return bool(self.stop), save_due

    def train_step(self) -> dict:
        i, j, y = self._draw()
        self.model.train()
        augment = self.cfg.augment and self.cfg.input_type == "xyz"
        if y is None:
            loss, terms = self._loss(self.ops[i], self.ops[j], augment)
        elif y[0] == "partial":  # X the full shape i, Y a part of shape j
            part = self.pool[j][y[1]]
            loss, terms = self._loss(self.ops[i], part.ops, augment, part.diag)
        else:  # X the shape i, Y a remeshing of shape j
            loss, terms = self._loss(self.ops[i], self.remade[j][y[1]].ops, augment)
        if not torch.isfinite(loss):
            name = self.names[j]
            if y is not None:
                kind = self.pool[j][y[1]].kind if y[0] == "partial" else self.remade[j][y[1]].way
                name += f" ({kind} {y[1]})"
            raise FmatchError(f"non-finite loss at step {self.step} (pair {self.names[i]}, {name})")
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.sched.step()
        self.step += 1
        out = {k: float(v.detach()) for k, v in terms.items()}
        out["loss"] = float(loss.detach())
        out.update(self.model.learned())
        return out

    def run(self) -> dict:
        """Train to cfg.steps. SIGINT/SIGTERM finish the current step, save, then raise
        KeyboardInterrupt, so the last checkpoint is always a consistent state."""
        import signal

        handler = lambda signum, frame: self.stop.append(signum)
        old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
        last_save = time.perf_counter()
        stats = {}
        stop = False
        try:
            while self.step < self.cfg.steps and not stop:
                t0 = time.perf_counter()  # a SIGINT lands in `stop`: the step always completes
                stats = self.train_step()
                self.elapsed += time.perf_counter() - t0
                if self.validator is not None and (self.step % self.val_every == 0 or self.step == self.cfg.steps):
                    stats["val_error"] = self.validator(self.model)
                    best = min((e for _, e in self.val_history), default=float("inf"))
                    self.val_history.append((self.step, stats["val_error"]))
                    if stats["val_error"] < best:
                        self.save(self.best_path)
                if self.on_step:
                    self.on_step(self.step, stats)
                stop, save_now = self._control(time.perf_counter() - last_save > self.cfg.checkpoint_every)
                if save_now:
                    self.save()
                    last_save = time.perf_counter()
            self.save()
        finally:
            for s, h in old.items():
                signal.signal(s, h)
        if stop:
            raise KeyboardInterrupt
        return stats
