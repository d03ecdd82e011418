"""Offline data: the `Transitions` batch of the graded contract, Minari loading, normalization, sampling.

A dataset is a flat batch of N transitions with episodes stored contiguously. An episode ends at index t
where `terminals[t] | timeouts[t]`: a terminal is a true end of the world (no bootstrap from s'), a
timeout is a truncation by the time limit (the world goes on; bootstrap from s').
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import tempfile
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch

# The embedded dataset, as a Minari id (namespace/name-vN): datasets/offrl/pointmaze-medium-stitch-v0/.
DEFAULT_DATASET = "offrl/pointmaze-medium-stitch-v0"
ROUTES_DATASET = "offrl/pointmaze-medium-routes-v0"  # whole start-to-goal routes of mixed quality
GAP_DATASET = "offrl/pointmaze-medium-gap-v0"  # the stitching segments less those through one corridor cell
HOPPER_DATASETS = ("offrl/hopper-medium-v0", "offrl/hopper-medium-replay-v0")  # Hopper-v5, the kit's online agent
OPTIONAL_DATASETS = HOPPER_DATASETS  # in the student zip only where course.toml's extra_datasets names them
GAP_CHECKPOINT = "iql-offline"  # beside the gap dataset's data/: offline IQL, what fine-tuning starts from
PRESET_FILE = "preset.json"  # beside data/: the hyperparameters the kit uses on that dataset


class DatasetError(ValueError):
    """A dataset that is missing or malformed; the message says what is wrong and where."""


@dataclass(frozen=True)
class Transitions:
    observations: np.ndarray       # [N, S] float32
    actions: np.ndarray            # [N, A] float32
    rewards: np.ndarray            # [N]    float32
    next_observations: np.ndarray  # [N, S] float32
    terminals: np.ndarray          # [N]    bool, true end: no bootstrap
    timeouts: np.ndarray           # [N]    bool, truncation

    def __post_init__(self):
        n = len(self.observations)
        for f in fields(self):
            array = getattr(self, f.name)
            if not isinstance(array, np.ndarray):
                raise DatasetError(f"Transitions.{f.name} must be a numpy array, got {type(array).__name__}")
            if len(array) != n:
                raise DatasetError(f"Transitions.{f.name} has {len(array)} rows, observations has {n}")
        for name in ("observations", "actions", "next_observations"):
            if getattr(self, name).ndim != 2:
                raise DatasetError(f"Transitions.{name} must be 2-D [N, dim], got shape {getattr(self, name).shape}")
        if self.observations.shape != self.next_observations.shape:
            raise DatasetError("observations and next_observations differ in shape")
        for name in ("rewards", "terminals", "timeouts"):
            if getattr(self, name).ndim != 1:
                raise DatasetError(f"Transitions.{name} must be 1-D [N], got shape {getattr(self, name).shape}")
        if n and not (self.terminals[-1] or self.timeouts[-1]):
            raise DatasetError("the last transition ends no episode: terminals[-1] | timeouts[-1] must be true")

    def __len__(self) -> int:
        return len(self.observations)

    @property
    def episode_ends(self) -> np.ndarray:
        """Bool [N]: True at the last transition of each episode."""
        return self.terminals | self.timeouts

    def select(self, mask: np.ndarray) -> "Transitions":
        return Transitions(**{f.name: getattr(self, f.name)[mask] for f in fields(self)})


def episode_slices(episode_ends: np.ndarray) -> list[slice]:
    """The index range of each episode, in dataset order."""
    ends = np.flatnonzero(episode_ends)
    starts = np.concatenate([[0], ends[:-1] + 1])
    return [slice(int(s), int(e) + 1) for s, e in zip(starts, ends)]


def episode_ids(episode_ends: np.ndarray) -> np.ndarray:
    """Int [N]: the index of the episode each transition belongs to."""
    ends = np.asarray(episode_ends, dtype=bool)
    return np.concatenate([[0], np.cumsum(ends[:-1])]).astype(np.int64)


VALIDATION_FRACTION = 0.1  # of a dataset's episodes, held out for offline evaluation and selection
VALIDATION_SEED = 0


def validation_episodes(n_episodes: int) -> np.ndarray:
    """Bool [n_episodes]: the held-out episodes, a fixed tenth drawn by a seeded permutation (not every k-th:
    a generator that cycles through kinds of episodes would give a biased pick)."""
    held_out = np.zeros(n_episodes, dtype=bool)
    order = np.random.default_rng(VALIDATION_SEED).permutation(n_episodes)
    held_out[order[:round(VALIDATION_FRACTION * n_episodes)]] = True
    return held_out


def split_validation(data: Transitions) -> tuple[Transitions, Transitions]:
    """(training, validation) transitions: whole episodes, those of `validation_episodes` held out."""
    held_out = validation_episodes(int(data.episode_ends.sum()))[episode_ids(data.episode_ends)]
    return data.select(~held_out), data.select(held_out)


SPLITS = ("all", "training")  # which of a dataset's episodes a run or an offline evaluation uses


def load_split(dataset: str | os.PathLike, split: str = "all") -> Transitions:
    """The dataset's transitions: all of them, or the training split (the validation tenth held out)."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}: choose from {', '.join(SPLITS)}")
    data = load_transitions(dataset)
    return split_validation(data)[0] if split == "training" else data


# ----------------------------------------------------------------------------------------- loading


def kit_root() -> Path:
    """The folder that holds `datasets/`: the repository or the unzipped student release."""
    here = Path(__file__).resolve()
    for parent in here.parents:
        if (parent / "datasets").is_dir():
            return parent
    return here.parents[1]


def reference_curves_path(dataset: str = DEFAULT_DATASET) -> Path:
    """A dataset's reference learning curves (`make reference-curves` writes them; plots and notebooks read
    them): notebooks/reference_curves.json for the default dataset, reference_curves_<name>.json otherwise."""
    name = "" if str(dataset) == DEFAULT_DATASET else f"_{Path(dataset).name}"
    return kit_root() / "notebooks" / f"reference_curves{name}.json"


def datasets_root() -> Path:
    """Where datasets are looked up: $OFFRL_DATASETS, else the kit's own datasets/ folder."""
    return Path(os.environ.get("OFFRL_DATASETS", kit_root() / "datasets"))


def minari_root() -> Path:
    """Minari's local folder, as Minari finds it: $MINARI_DATASETS_PATH, else ~/.minari/datasets."""
    return Path(os.environ.get("MINARI_DATASETS_PATH", Path.home() / ".minari" / "datasets"))


def dataset_path(dataset: str | os.PathLike) -> Path:
    """A path to a Minari dataset folder, or a dataset id under datasets_root() or, for any other Minari id
    ("mujoco/hopper/medium-v0"), in Minari's local folder (`minari download` fills it; the kit never downloads)."""
    path = Path(dataset)
    if path.is_dir():
        return path
    for root in (datasets_root(), minari_root()):
        if (root / str(dataset)).is_dir():
            return root / str(dataset)
    known = sorted(str(p.parent.relative_to(root)) for root in (datasets_root(), minari_root()) if root.is_dir()
                   for p in root.glob("**/data") if (p / "metadata.json").is_file())
    raise DatasetError(f"no dataset {str(dataset)!r} in {datasets_root()} or Minari's folder {minari_root()} "
                       f"(known: {', '.join(known) or 'none'}); `make datasets` regenerates the kit's datasets, and "
                       f"`minari download {dataset}` on a machine with internet fetches a Minari one (copy its "
                       "~/.minari/datasets here, or set MINARI_DATASETS_PATH)")


def run_name(dataset: str | os.PathLike) -> str:
    """The folder name of a dataset's runs: "pointmaze-medium-stitch-v0" for offrl/pointmaze-medium-stitch-v0,
    "hopper-medium-v0" for mujoco/hopper/medium-v0 (a folder path: its name)."""
    parts = Path(dataset).parts
    return Path(dataset).name if Path(dataset).is_dir() or len(parts) < 3 else "-".join(parts[1:])


def reference_scores(metadata: dict) -> tuple[float, float] | None:
    """The dataset's (ref_min_score, ref_max_score), D4RL's normalization (a score of 0 at the min, 100 at the
    max), or None where the dataset has none (Minari writes them only when its author gave them)."""
    low, high = metadata.get("ref_min_score"), metadata.get("ref_max_score")
    try:
        low, high = float(low), float(high)
    except (TypeError, ValueError):
        return None
    return (low, high) if np.isfinite(low) and np.isfinite(high) and high != low else None


def load_metadata(dataset: str | os.PathLike) -> dict:
    path = dataset_path(dataset) / "data" / "metadata.json"
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{path} is missing: not a Minari dataset folder") from None
    except json.JSONDecodeError as err:
        raise DatasetError(f"{path} is not valid JSON: {err}") from None


def load_preset(dataset: str | os.PathLike) -> dict[str, dict]:
    """The dataset's hyperparameter preset, algo -> config values (`preset.json`; none: {})."""
    path = dataset_path(dataset) / PRESET_FILE
    if not path.is_file():
        return {}
    try:
        algos = json.loads(path.read_text()).get("algos", {})
    except (json.JSONDecodeError, AttributeError) as err:
        raise DatasetError(f"{path} is not a JSON object with an \"algos\" mapping: {err}") from None
    if not isinstance(algos, dict) or not all(isinstance(v, dict) for v in algos.values()):
        raise DatasetError(f"{path}: \"algos\" must map each algorithm to its config values")
    return algos


def load_transitions(dataset: str | os.PathLike, cache: bool = True) -> Transitions:
    """Read a Minari dataset into flat `Transitions` (observations as float32, flags as bool).

    Reading thousands of small HDF5 episodes takes seconds, so the flat arrays are kept in memory (the last
    few datasets) and, with `cache`, in a file under the user's cache folder (`OFFRL_CACHE`, else
    `$XDG_CACHE_HOME/offrl` or `~/.cache/offrl`) named by the SHA-256 of the HDF5 file: any change to the data
    is a new name. The grader reads without the file cache (it trusts no file another process could write).
    """
    path = dataset_path(dataset).resolve()
    load_metadata(path)
    source = path / "data" / "main_data.hdf5"
    try:
        digest = hashlib.sha256(source.read_bytes()).hexdigest()
    except OSError as err:
        raise DatasetError(f"cannot read the Minari dataset at {path}: {err}") from None
    flat = _flat_transitions(source, digest, cache)
    return Transitions(**{f.name: getattr(flat, f.name).copy() for f in fields(Transitions)})


CACHE_FILES = 8  # the cache folder keeps the most recently used datasets


def cache_folder() -> Path:
    default = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "offrl"
    return Path(os.environ.get("OFFRL_CACHE") or default)


@functools.lru_cache(maxsize=4)
def _flat_transitions(source: Path, digest: str, cache: bool) -> Transitions:
    cached = cache_folder() / f"transitions-{digest[:32]}.npz"
    if cache and cached.is_file():
        try:
            with np.load(cached, allow_pickle=False) as arrays:
                flat = Transitions(**{f.name: arrays[f.name] for f in fields(Transitions)})
            os.utime(cached)
            return flat
        except (OSError, ValueError, KeyError, DatasetError):
            pass  # a damaged cache file is rewritten below
    flat = _read_minari(source)
    if cache:
        _write_cache(cached, flat)
    return flat


def _write_cache(target: Path, flat: Transitions) -> None:
    """Atomically (a whole file or none), best effort: an unwritable cache folder only costs time."""
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=target.parent, suffix=".tmp", delete=False) as f:
            np.savez(f, **{field.name: getattr(flat, field.name) for field in fields(Transitions)})
        os.replace(f.name, target)
        for old in sorted(target.parent.glob("transitions-*.npz"), key=lambda p: p.stat().st_mtime)[:-CACHE_FILES]:
            old.unlink()
    except OSError:
        pass


def _read_minari(source: Path) -> Transitions:
    """Minari's HDF5 layout, read through h5py's low-level API: groups `episode_<id>` in id order, each with
    observations (an array, or a group whose `observation` member is one), actions, rewards, terminations,
    truncations. Minari's own reader (`MinariDataset.iterate_episodes`) gives the same arrays (tests/offrl/test_data.py
    compares them) through h5py's high-level objects, whose bookkeeping costs more than the data at thousands of
    small episodes, and the grader reads every dataset afresh (no file cache)."""
    import h5py

    path = source.parent.parent
    try:
        with h5py.File(source, "r") as f:
            names = sorted((k for k in f if k.startswith("episode_")), key=lambda k: int(k.split("_", 1)[1]))
            if not names:
                raise DatasetError(f"the dataset at {path} holds no episodes")
            dict_obs = isinstance(f[names[0]]["observations"], h5py.Group)
            episodes = [_read_episode(f[name].id, dict_obs) for name in names]
    except DatasetError:
        raise
    except Exception as err:  # h5py raises many types for a damaged file
        raise DatasetError(f"cannot read the Minari dataset at {path}: {type(err).__name__}: {err}") from None
    parts = {f.name: [] for f in fields(Transitions)}
    for name, (obs, actions, rewards, terminations, truncations) in zip(names, episodes):
        obs = obs.astype(np.float32, copy=False)
        steps = len(actions)
        if len(obs) != steps + 1:
            raise DatasetError(f"episode {name.split('_', 1)[1]} of {path}: {len(obs)} observations for {steps} "
                               f"actions (Minari stores one more observation than actions)")
        if steps == 0:
            continue
        terminals = terminations.astype(bool)
        timeouts = truncations.astype(bool) & ~terminals
        if not (terminals[-1] or timeouts[-1]):
            timeouts[-1] = True  # an episode cut short by the recorder is a truncation
        parts["observations"].append(obs[:-1])
        parts["next_observations"].append(obs[1:])
        parts["actions"].append(actions.astype(np.float32, copy=False).reshape(steps, -1))
        parts["rewards"].append(rewards.astype(np.float32, copy=False))
        parts["terminals"].append(terminals)
        parts["timeouts"].append(timeouts)
    return Transitions(**{k: np.concatenate(v) for k, v in parts.items()})


def _read_episode(group, dict_obs: bool) -> list[np.ndarray]:
    from h5py import h5d, h5g, h5s

    def read(parent, name: bytes) -> np.ndarray:
        dataset = h5d.open(parent, name)
        out = np.empty(dataset.shape, dtype=dataset.dtype)
        dataset.read(h5s.ALL, h5s.ALL, out)
        return out

    obs = read(h5g.open(group, b"observations"), b"observation") if dict_obs else read(group, b"observations")
    return [obs] + [read(group, name) for name in (b"actions", b"rewards", b"terminations", b"truncations")]


# ----------------------------------------------------------------------------------- normalization


@dataclass(frozen=True)
class Normalizer:
    """Observation normalization by the dataset's statistics, the same at training and at evaluation."""

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, observations: np.ndarray, eps: float = 1e-3) -> "Normalizer":
        return cls(observations.mean(0).astype(np.float32), (observations.std(0) + eps).astype(np.float32))

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return ((obs - self.mean) / self.std).astype(np.float32)

    def inverse(self, obs: np.ndarray) -> np.ndarray:
        return (obs * self.std + self.mean).astype(np.float32)

    def apply(self, data: Transitions) -> Transitions:
        return Transitions(observations=self(data.observations), actions=data.actions, rewards=data.rewards,
                           next_observations=self(data.next_observations), terminals=data.terminals,
                           timeouts=data.timeouts)

    def to_json(self) -> dict:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_json(cls, values: dict) -> "Normalizer":
        return cls(np.asarray(values["mean"], dtype=np.float32), np.asarray(values["std"], dtype=np.float32))


# ---------------------------------------------------------------------------------------- sampling


@dataclass
class Batch:
    """A minibatch as torch tensors. `returns` is set only for algorithms that precompute them (AWR)."""

    observations: torch.Tensor       # [B, S]
    actions: torch.Tensor            # [B, A]
    rewards: torch.Tensor            # [B]
    next_observations: torch.Tensor  # [B, S]
    terminals: torch.Tensor          # [B] float, 1.0 where s' is a true end
    returns: torch.Tensor | None = None  # [B]


class BatchSampler:
    """Uniform minibatches with replacement, from one [N, columns] tensor held on the training device: a
    batch is one row gather, and its fields are views of the gathered rows."""

    def __init__(self, data: Transitions, batch_size: int, seed: int, device: torch.device | str = "cpu",
                 returns: np.ndarray | None = None):
        if len(data) == 0:
            raise DatasetError("cannot sample from an empty dataset")
        if returns is not None and len(returns) != len(data):
            raise DatasetError(f"returns has {len(returns)} rows for {len(data)} transitions")
        self.batch_size, self.device, self.size = batch_size, torch.device(device), len(data)
        fields = {"observations": data.observations, "actions": data.actions, "rewards": data.rewards,
                  "next_observations": data.next_observations, "terminals": data.terminals}
        if returns is not None:
            fields["returns"] = returns
        columns = [np.asarray(a, dtype=np.float32).reshape(self.size, -1) for a in fields.values()]
        self.rows = torch.as_tensor(np.concatenate(columns, axis=1), device=self.device)
        self.names, self.widths = list(fields), [c.shape[1] for c in columns]
        self.flat = {name: np.ndim(a) == 1 for name, a in fields.items()}  # [B] rather than [B, 1]
        self.generator = torch.Generator(device="cpu").manual_seed(seed)

    def sample(self) -> Batch:
        idx = torch.randint(self.size, (self.batch_size,), generator=self.generator)
        parts = self.rows.index_select(0, idx.to(self.device)).split(self.widths, dim=1)
        return Batch(**{name: part.squeeze(1) if self.flat[name] else part for name, part in zip(self.names, parts)})
