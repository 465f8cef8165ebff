"""Top-level configuration: ``data`` + ``model`` + ``train`` + ``eval`` sections.

One :class:`Config` describes a run completely; it is saved beside every run (``config.yaml``)
and inside every checkpoint (as a plain dict), so a run can be resumed or evaluated from its
folder alone.

* Sections are dataclasses; the ``model`` section is :class:`t2s.models.config.ModelConfig`
  (owned by the model package; this module only reads and writes it generically).
* YAML files may name a ``base:`` preset (or file) that they modify, e.g. ``configs/tiny.yaml``
  starts from ``lite``. Presets are the files ``configs/<name>.yaml``.
* Command-line overrides are ``key=value`` with dotted keys (``train.lr=3e-4``,
  ``model.num_queries=30``). Values are parsed as YAML scalars/lists and checked against the
  field's type; an unknown key or a wrongly typed value raises :class:`ConfigError` naming
  the key, the valid keys (with the closest match) or the expected type.
"""
from __future__ import annotations

import copy

import dataclasses
import difflib
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from .io import atomic_write_text
from .sensors import MODALITIES

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
PAPER_POINT_RANGE = (0.0, -25.6, -3.0, 51.2, 25.6, 2.0)


class ConfigError(ValueError):
    """A bad configuration: unknown key, wrong type, unreadable file (the message says which)."""


@dataclass
class DataConfig:
    """Where frames come from and how a training sample is made from one.

    The sensor set and the point range are the model's (``model.sensors``,
    ``model.point_range``): one source of truth for what is loaded and what is built.
    """

    root: str = "data/synth"            # VoD-layout root (relative paths resolve from the cwd)
    train_split: str = "train"
    val_split: str = "val"
    image_scale: float = 1.0            # input image size relative to VoD's 1936 x 1216 camera
    #   (folded into lidar2img); a root written smaller (synthetic --image-scale s, recorded in
    #   its synth.json) is resized by min(1, image_scale / s), so presets mean the same on
    #   every root and images are never enlarged
    range_filter: bool = True           # drop points / boxes outside point_range (paper: on)
    flip_prob: float = 0.5              # random mirror about the LiDAR x axis in training
    flip_side_prompts: str = "rewrite"  # rewrite | skip: a flipped sample's side words
    #   ("on the left") are swapped, and a prompt they cannot be swapped in safely is not
    #   flipped (rewrite); or no sample whose prompt names a side is flipped (skip);
    #   t2s.data.flip
    repeat: int = 2                     # RepeatDataset factor (paper: 2)
    max_lidar_points: int = 0           # 0 = keep all; else random subsample in training (CPU)
    num_workers: int = 0
    cache_dir: str = ""                 # "" = off; else prepared samples are kept here, one file
    #   a frame (absolute, or relative to the user's cache folder: $T2S_CACHE, else
    #   $XDG_CACHE_HOME/t2s, else ~/.cache/t2s; never inside data.root;
    #   t2s.data.dataset.cache_folder / SampleCache, invalidated when the frame's files or the
    #   data code change)


@dataclass
class TrainConfig:
    """Optimisation and bookkeeping of :func:`t2s.engine.train.train`."""

    epochs: int = 80
    batch_size: int = 2                 # per process (per GPU under torchrun)
    lr: float = 1e-4
    weight_decay: float = 1e-4
    grad_clip: float = 35.0             # max gradient norm; 0 disables
    scheduler: str = "cosine"           # cosine | step | constant; the horizon is the budget:
    #   max_steps when set, else time_budget_s when set (the lr follows the share of the training
    #   time spent), else epochs; cosine reaches its floor (0.001 * lr) at the budget's last step
    warmup_steps: int = 0               # linear warm-up from 0.001 * lr
    step_milestones: tuple = ()         # fractions of the run for the `step` scheduler
    max_steps: int = 0                  # 0 = epochs * steps per epoch; else stop after this many
    time_budget_s: float = 0.0          # 0 = none; else stop (and checkpoint) after this wall time
    ema_decay: float = 0.0              # 0 = off; else an exponential moving average of the
    #   weights (decay min(ema_decay, (1 + n) / (10 + n)) at update n), which evaluation and
    #   the checkpoint's model use (t2s.engine.ema)
    modality_dropout: float = 0.0       # probability that a training sample loses one of its
    #   modalities (never all of them; drawn from (seed, epoch, index); t2s.data.dataset)
    seed: int = 0
    deterministic: bool = False         # torch.use_deterministic_algorithms + 1 thread
    num_threads: int = 0                # 0 = torch default
    log_every: int = 10                 # JSONL log line every N steps
    eval_every: int = 0                 # 0 = only at the end; else every N steps
    eval_every_s: float = 0.0           # also evaluate every N seconds of training time (curves)
    ckpt_every: int = 0                 # 0 = only at the end; else every N steps
    eval_max_frames: int = 0            # 0 = whole val split in periodic evaluations
    eval_at_end: bool = True            # evaluate on data.val_split after the last step
    device: str = "auto"                # auto | cpu | cuda
    loss: typing.Any = field(default_factory=lambda: _default_loss())  # a section:
    #   t2s.models.config.LossConfig (w_cls, w_l1, w_iou, lambda_aux, w_class, cls_loss, ...)
    norm_eval: bool = False             # keep BatchNorm layers in eval mode while training
    heatmap_weight: float = 1.0         # weight of the heatmap query-init loss (query_init=heatmap)


@dataclass
class EvalConfig:
    """Inference and the report of :func:`t2s.engine.infer.evaluate`."""

    split: str = "val"
    score_threshold: float = 0.1        # paper: 0.1
    nms: str = "bev_iou"                # bev_iou | circle | none (t2s.models.postprocess)
    nms_threshold: float = 0.2          # paper: 0.2
    max_boxes: int = 300                # paper: 300
    batch_size: int = 2
    drops: tuple = ()                   # extra modality-dropout runs (names of MODALITIES)


def _model_config_class():
    from .models.config import ModelConfig  # lazy: the model package (torch) loads on use
    return ModelConfig


def _default_model():
    return _model_config_class()()


def _default_loss():
    from .models.config import LossConfig  # lazy: the model package (torch) loads on use
    return LossConfig()


@dataclass
class Config:
    data: DataConfig = field(default_factory=DataConfig)
    model: typing.Any = field(default_factory=_default_model)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    SECTIONS = ("data", "model", "train", "eval")

    # -- dict round trip -------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {name: _to_plain(getattr(self, name)) for name in self.SECTIONS}

    @classmethod
    def from_dict(cls, d: dict, source: str = "<dict>") -> "Config":
        cfg = cls()
        update_config(cfg, d, source=source)
        return cfg.validate(source)

    def override(self, items) -> "Config":
        """Apply ``key=value`` strings (dotted keys) in place; returns self."""
        for item in items:
            if "=" not in item:
                raise ConfigError(f"override {item!r} is not of the form key=value "
                                  f"(e.g. train.lr=3e-4)")
            key, _, raw = item.partition("=")
            try:
                value = yaml.safe_load(raw) if raw.strip() != "" else ""
            except yaml.YAMLError as e:
                raise ConfigError(f"override {item!r}: value is not valid YAML ({e})") from None
            set_value(self, key.strip(), value, source="command line")
        return self

    def validate(self, source: str = "config") -> "Config":
        """Check cross-field rules; model errors are re-raised as ConfigError."""
        try:
            self.model.validate()
            self.train.loss.validate()
        except ValueError as e:
            raise ConfigError(f"{source}: {e}") from None
        if self.train.batch_size < 1 or self.eval.batch_size < 1:
            raise ConfigError(f"{source}: batch sizes must be >= 1")
        if not 0.0 <= self.data.flip_prob <= 1.0:
            raise ConfigError(f"{source}: data.flip_prob must be in [0, 1], got "
                              f"{self.data.flip_prob}")
        if self.data.flip_side_prompts not in ("rewrite", "skip"):
            raise ConfigError(f"{source}: data.flip_side_prompts must be rewrite or skip, got "
                              f"{self.data.flip_side_prompts!r}")
        if self.data.repeat < 1:
            raise ConfigError(f"{source}: data.repeat must be >= 1, got {self.data.repeat}")
        if not 0.0 <= self.train.ema_decay < 1.0:
            raise ConfigError(f"{source}: train.ema_decay must be in [0, 1) (0 = off), got "
                              f"{self.train.ema_decay}")
        if not 0.0 <= self.train.modality_dropout <= 1.0:
            raise ConfigError(f"{source}: train.modality_dropout must be in [0, 1], got "
                              f"{self.train.modality_dropout}")
        if self.train.scheduler not in ("cosine", "step", "constant"):
            raise ConfigError(f"{source}: train.scheduler must be cosine, step or constant, "
                              f"got {self.train.scheduler!r}")
        bad = [d for d in self.eval.drops if d not in MODALITIES]
        if bad:
            raise ConfigError(f"{source}: eval.drops {bad} are not among {list(MODALITIES)}")
        return self

    def save(self, path) -> None:
        atomic_write_text(path, yaml.safe_dump(self.to_dict(), sort_keys=False))


# ---------------------------------------------------------------------------------------------
def _to_plain(obj):
    if dataclasses.is_dataclass(obj):
        return {f.name: _to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [_to_plain(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): _to_plain(v) for k, v in obj.items()}
    return obj


def _field_types(obj) -> dict:
    hints = typing.get_type_hints(type(obj))
    return {f.name: hints.get(f.name, typing.Any) for f in dataclasses.fields(obj)}


def _unknown(key, valid, where):
    close = difflib.get_close_matches(key.split(".")[-1], list(valid), n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    return ConfigError(f"{where}: unknown config key {key!r}{hint} "
                       f"(valid keys here: {', '.join(sorted(valid))})")


def coerce(value, typ, key: str, where: str):
    """Check / convert ``value`` to the annotated type ``typ`` (ints widen to floats)."""
    origin = typing.get_origin(typ)
    args = typing.get_args(typ)
    bad = ConfigError(f"{where}: {key!r} expects {getattr(typ, '__name__', typ)}, "
                      f"got {value!r} ({type(value).__name__})")
    if typ is typing.Any:
        return value
    if origin is typing.Union or (origin is not None and str(origin) == "<class 'types.UnionType'>"):
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return coerce(value, a, key, where)
            except ConfigError:
                pass
        raise bad
    if typ is bool:
        if isinstance(value, bool):
            return value
        raise bad
    if typ is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise bad
    if typ is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):  # YAML 1.1 reads "3e-4" (no dot) as a string
            try:
                return float(value)
            except ValueError:
                pass
        raise bad
    if typ is str:
        if isinstance(value, str):
            return value
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return str(value)   # a numeric split name or root, e.g. split=1
        raise bad
    if typ in (tuple, list) or origin in (tuple, list):
        if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)):
            if value is None:
                return ()
            raise bad
        if args and args[-1] is not Ellipsis and len(args) == len(value):
            return tuple(coerce(v, a, key, where) for v, a in zip(value, args))
        if args:
            return tuple(coerce(v, args[0], key, where) for v in value)
        return tuple(value)
    if typ is dict or origin is dict:
        if isinstance(value, dict):
            return dict(value)
        raise bad
    if dataclasses.is_dataclass(typ):
        raise ConfigError(f"{where}: {key!r} is a section; set its keys ({key}.<name>=...)")
    return value


def set_value(cfg, dotted: str, value, source: str = "<override>") -> None:
    """Set ``cfg.<dotted>`` with type checking; nested dataclasses are walked by the dots."""
    parts = dotted.split(".")
    obj = cfg
    for i, name in enumerate(parts):
        types = _field_types(obj)
        if name not in types:
            raise _unknown(".".join(parts[:i + 1]), types, source)
        if i == len(parts) - 1:
            current = getattr(obj, name)
            if dataclasses.is_dataclass(current):
                if not isinstance(value, dict):
                    raise ConfigError(f"{source}: {dotted!r} is a section; give a mapping "
                                      f"or set its keys ({dotted}.<name>=...)")
                update_config(current, value, source=source, prefix=dotted + ".")
            else:
                setattr(obj, name, coerce(value, types[name], dotted, source))
        else:
            obj = getattr(obj, name)
            if not dataclasses.is_dataclass(obj):
                raise ConfigError(f"{source}: {'.'.join(parts[:i + 1])!r} is a value, "
                                  f"not a section (cannot set {dotted!r})")


def update_config(obj, d: dict, source: str = "<dict>", prefix: str = "") -> None:
    if not isinstance(d, dict):
        raise ConfigError(f"{source}: expected a mapping of config sections, got "
                          f"{type(d).__name__}")
    for key, value in d.items():
        _set_nested(obj, str(key), value, source, prefix)


def _set_nested(obj, key, value, source, prefix):
    types = _field_types(obj)
    if key not in types:
        raise _unknown(prefix + key, types, source)
    current = getattr(obj, key)
    if dataclasses.is_dataclass(current):
        if not isinstance(value, dict):
            raise ConfigError(f"{source}: {prefix + key!r} is a section; give a mapping")
        update_config(current, value, source, prefix + key + ".")
    else:
        setattr(obj, key, coerce(value, types[key], prefix + key, source))


# ---------------------------------------------------------------------------------------------
def preset_path(name_or_path) -> Path:
    """``"lite"`` -> configs/lite.yaml; an existing path is returned as is."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        return p
    cand = CONFIG_DIR / f"{name_or_path}.yaml"
    if cand.exists():
        return cand
    names = sorted(q.stem for q in CONFIG_DIR.glob("*.yaml"))
    raise ConfigError(f"no config preset {name_or_path!r} (presets: {', '.join(names)}; "
                      f"or give a path to a .yaml file)")


def _read_yaml(path: Path, seen=()) -> list:
    """Layers of raw dicts, base first (``base:`` keys followed, cycles rejected)."""
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        d = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML ({e})") from None
    if not isinstance(d, dict):
        raise ConfigError(f"{path}: top level must be a mapping of sections "
                          f"({', '.join(Config.SECTIONS)})")
    layers = []
    base = d.pop("base", None)
    if base is not None:
        bp = preset_path(base) if not str(base).endswith((".yaml", ".yml")) \
            else (path.parent / base)
        if bp.resolve() in seen:
            raise ConfigError(f"{path}: 'base' chain loops back to {bp}")
        layers += _read_yaml(bp, seen + (path.resolve(),))
    layers.append((path, d))
    return layers


def load_config(name_or_path, overrides=()) -> Config:
    """Load a preset name or YAML file, follow its ``base:``, then apply ``key=value`` items."""
    path = preset_path(name_or_path)
    cfg = Config()
    for src, d in _read_yaml(path):
        update_config(cfg, d, source=str(src))
    cfg.override(overrides)
    return cfg.validate(str(path) + (" + overrides" if overrides else ""))


# Options added after runs were stored, with the value those runs were trained with: a stored
# config that lacks one gets that value, so an old run still loads and still means what it did.
LEGACY_DEFAULTS = {("model", "modality_norm"): "none", ("model", "box_init"): "zero",
                   ("train", "loss", "giou_yaw"): "free"}


def config_from_dict(d: dict, source: str = "<checkpoint>") -> Config:
    """A stored run's config (checkpoint, config.yaml); options it predates take their
    :data:`LEGACY_DEFAULTS` value."""
    d = copy.deepcopy(d)
    for path, value in LEGACY_DEFAULTS.items():
        node = d.get(path[0])
        if not isinstance(node, dict):
            continue                        # no such section stored: nothing to read as old
        for key in path[1:-1]:
            node = node.setdefault(key, {})
        node.setdefault(path[-1], value)
    return Config.from_dict(d, source=source)
