"""The on-disk dataset: a folder of memory-mappable shards and a JSON manifest.

Layout (format ``selfmodel-dataset``, version 1)::

    DIR/
      dataset.json                  manifest: robot, joint names, link names, normalizer
                                    (scene bounds + joint limits), rig, seed, points per pose,
                                    source, target pose count
      split.json                    {"train": [...], "val": [...], "test": [...]} pose indices
      shards/
        poses_0000000_0000100/      poses [0, 100), one .npy file per field:
          joints_rad.npy            (P, dof)        float64  commanded joint angles
          points_q.npy              (P, N, 3)       uint16   fused cloud, quantized in the
                                                             scene bounds: p_m = bounds_min_m
                                                             + q * (bounds_max_m - bounds_min_m)
                                                             / 65535 (steps of ~0.014 mm for
                                                             the wx200's 0.9 m bounds)
          normals_q.npy             (P, N, 3)       int8     unit outward normals x 127
          n_voxels.npy              (P,)            int32    distinct 2 mm voxels observed
          ee_m.npy                  (P, 3)          float64  end-effector point (NaN: unknown)
          T_world_link.npy          (P, L, 4, 4)    float32  link frames (only when known)
          camera.npy                (P, N)          uint8    index into the rig's cameras of
                                                             the view that saw each point
                                                             (only when known)
          sha256.json               the sha256 of each file above, written with the shard
                                    (``selfmodel info --verify``; absent in older datasets)

Points and normals are quantized on disk (9 bytes a point instead of 24) and returned as
floats by :class:`Dataset`; :func:`write_shard` takes floats and quantizes them with the
bounds in the folder's ``dataset.json`` (written first). Every shard is written into a temporary folder and renamed into place, and the manifest is
replaced atomically, so a killed job leaves only whole shards. Shards may have any length;
together they cover poses 0..n-1 without gaps. Appending adds shards.

Opening a :class:`Dataset` checks every shard file of the covered poses against the manifest
(present, dtype, shape, size on disk: a truncated, emptied or deleted file is refused at once)
and refuses NaN or infinite joint angles; :meth:`Dataset.verify_checksums` recomputes the
sha256 of the files. :func:`write_shard` refuses non-finite joints, points and normals.

The ground truth (``ee_m``, ``T_world_link``) is for evaluation and the end-effector head;
the self-model never reads it.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import tempfile
from bisect import bisect_right
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._io import read_json_record
from ..errors import SelfModelError
from ..normalizer import Normalizer
from ..robots import Robot, RobotSpec, spec_from_record
from .ply import write_ply

FORMAT = "selfmodel-dataset"
VERSION = 1
SHARD_RE = re.compile(r"^poses_(\d{7})_(\d{7})$")
FIELDS = ("joints_rad", "points_m", "normals", "n_voxels", "ee_m")
#: Fields stored quantized: (file stem, on-disk dtype).
QUANTIZED = {"points_m": ("points_q", np.uint16), "normals": ("normals_q", np.int8)}
POINT_LEVELS = 65535
NORMAL_LEVELS = 127
OPTIONAL_FIELDS = ("T_world_link", "camera")
#: On-disk dtype of every shard file, by file stem.
STORED_DTYPES = {"joints_rad": np.float64, "points_q": np.uint16, "normals_q": np.int8, "n_voxels": np.int32,
                 "ee_m": np.float64, "T_world_link": np.float32, "camera": np.uint8}
#: The dataset folder's files: the manifest, the split and the folder of shards.
MANIFEST, SPLIT, SHARDS = "dataset.json", "split.json", "shards"
#: The file in each shard that holds the sha256 of its other files (written with the shard).
CHECKSUMS = "sha256.json"
CHECKSUM_FORMAT = "selfmodel-shard-checksums"
SPLIT_BLOCK = 20  # every 20 consecutive poses: 18 train, 1 val, 1 test
SPLIT_COUNTS = {"train": 18, "val": 1, "test": 1}


def shard_name(start: int, end: int) -> str:
    return f"poses_{start:07d}_{end:07d}"


class Quantizer:
    """Storage encoding of points (uint16 in the scene bounds) and normals (int8)."""

    def __init__(self, bounds_min_m, bounds_max_m):
        self.lo = np.asarray(bounds_min_m, dtype=np.float64)
        self.step = (np.asarray(bounds_max_m, dtype=np.float64) - self.lo) / POINT_LEVELS

    @classmethod
    def of(cls, root: Path) -> "Quantizer":
        n = read_manifest(root)["normalizer"]
        return cls(n["bounds_min_m"], n["bounds_max_m"])

    def encode_points(self, p_m: np.ndarray) -> np.ndarray:
        q = np.rint((np.asarray(p_m, dtype=np.float64) - self.lo) / self.step)
        return np.clip(q, 0, POINT_LEVELS).astype(np.uint16)

    def decode_points(self, q: np.ndarray, dtype=np.float64) -> np.ndarray:
        return (q.astype(dtype) * self.step.astype(dtype) + self.lo.astype(dtype)).astype(dtype)

    @staticmethod
    def encode_normals(n: np.ndarray) -> np.ndarray:
        return np.clip(np.rint(np.asarray(n, dtype=np.float64) * NORMAL_LEVELS), -NORMAL_LEVELS, NORMAL_LEVELS).astype(np.int8)

    @staticmethod
    def decode_normals(q: np.ndarray, dtype=np.float64) -> np.ndarray:
        n = q.astype(dtype)
        return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), np.asarray(1e-12, dtype))


def write_shard(root: Path, start: int, arrays: dict[str, np.ndarray]) -> Path:
    """Write poses [start, start + P) atomically as one shard; returns its folder.

    ``arrays`` holds float ``points_m`` (P, N, 3) and ``normals`` (P, N, 3), ``joints_rad``,
    ``n_voxels``, ``ee_m`` and optionally ``T_world_link``; ``root/dataset.json`` must exist
    (its bounds quantize the points). Non-finite joints, points or normals are refused before
    anything is written. The files and their sha256 (``CHECKSUMS``) go into a temporary
    folder that is renamed into place; a failed write (a full disk) removes it and raises
    :class:`SelfModelError`."""
    P = len(arrays["joints_rad"])
    for k in FIELDS:
        if k not in arrays:
            raise ValueError(f"shard lacks field {k}")
        if len(arrays[k]) != P:
            raise ValueError(f"shard field {k} has {len(arrays[k])} rows, expected {P}")
    for k in ("joints_rad", "points_m", "normals"):
        bad = ~np.isfinite(np.asarray(arrays[k], dtype=np.float64)).reshape(P, -1).all(axis=1)
        if bad.any():
            raise SelfModelError(f"refusing to write pose {start + int(np.argmax(bad))}: its {k} contain NaN or infinity")
    quant = Quantizer.of(root)
    shards = Path(root) / SHARDS
    final = shards / shard_name(start, start + P)
    tmp = None
    try:
        shards.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{final.name}-", dir=shards))
        sums = {}
        for k, a in arrays.items():
            if a is None:
                continue
            if k == "points_m":
                stem, data = QUANTIZED[k][0], quant.encode_points(a)
            elif k == "normals":
                stem, data = QUANTIZED[k][0], quant.encode_normals(a)
            else:
                stem, data = k, np.ascontiguousarray(a, dtype=STORED_DTYPES[k])
            sums[f"{stem}.npy"] = _save_npy(tmp / f"{stem}.npy", data)
        _save_bytes(tmp / CHECKSUMS, (json.dumps({"format": CHECKSUM_FORMAT, "sha256": sums}, indent=1) + "\n").encode())
        os.rename(tmp, final)
    except OSError as e:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        raise SelfModelError(f"cannot write shard {final.name} in {shards}: {e.strerror or e}") from None
    except BaseException:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


class _HashingFile:
    """A binary file that hashes what is written to it (np.save writes through ``write``)."""

    def __init__(self, f):
        self.f, self.h = f, hashlib.sha256()

    def write(self, b) -> int:
        self.h.update(b)
        return self.f.write(b)


def _save_npy(path: Path, data: np.ndarray) -> str:
    """Write ``data`` as ``.npy`` (flushed to disk); returns the file's sha256."""
    with open(path, "wb") as f:
        w = _HashingFile(f)
        np.save(w, data, allow_pickle=False)
        f.flush()
        os.fsync(f.fileno())
    return w.h.hexdigest()


def _save_bytes(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def clean_temporary(root: Path) -> None:
    """Remove leftovers of a killed writer (temporary shard folders)."""
    shards = Path(root) / SHARDS
    if shards.is_dir():
        for p in shards.iterdir():
            if p.name.startswith(".tmp-"):
                shutil.rmtree(p, ignore_errors=True)


def list_shards(root: Path) -> list[tuple[int, int, Path]]:
    shards = Path(root) / SHARDS
    out = []
    if shards.is_dir():
        for p in shards.iterdir():
            m = SHARD_RE.match(p.name)
            if m and p.is_dir():
                out.append((int(m.group(1)), int(m.group(2)), p))
    return sorted(out)


def covered_prefix(shards: list[tuple[int, int, Path]]) -> int:
    """Number of poses 0..n-1 covered without a gap."""
    n = 0
    for s, e, _ in shards:
        if s != n:
            break
        n = e
    return n


def missing_ranges(shards: list[tuple[int, int, Path]], target: int, chunk: int) -> list[tuple[int, int]]:
    """Pose ranges [s, e) of at most ``chunk`` poses not yet covered below ``target``."""
    have = np.zeros(target, bool)
    for s, e, _ in shards:
        have[s : min(e, target)] = True
    out = []
    i = 0
    while i < target:
        if have[i]:
            i += 1
            continue
        j = i
        while j < target and not have[j] and j - i < chunk:
            j += 1
        out.append((i, j))
        i = j
    return out


def make_split(n: int, seed: int) -> dict[str, list[int]]:
    """Seeded 90 / 5 / 5 split, stable under appending: each block of 20 consecutive poses
    is split 18 / 1 / 1 by a permutation drawn from (seed, block)."""
    labels = np.array(["train"] * SPLIT_COUNTS["train"] + ["val"] * SPLIT_COUNTS["val"] + ["test"] * SPLIT_COUNTS["test"])
    out: dict[str, list[int]] = {"train": [], "val": [], "test": []}
    for b in range(0, n, SPLIT_BLOCK):
        perm = np.random.default_rng(np.random.SeedSequence([int(seed), 2, b // SPLIT_BLOCK])).permutation(SPLIT_BLOCK)
        for k in range(b, min(b + SPLIT_BLOCK, n)):
            out[str(labels[perm[k - b]])].append(k)
    return out


# ----------------------------------------------------------------------------------------
# the manifest
# ----------------------------------------------------------------------------------------
def read_manifest(root: Path) -> dict:
    m = read_json_record(root, MANIFEST, FORMAT, "dataset", ("robot", "normalizer", "link_names", "points_per_pose", "seed"))
    if m.get("version") != VERSION:
        raise SelfModelError(f"{Path(root) / MANIFEST} has format version {m.get('version')}; this selfmodel reads version {VERSION}")
    return m


# ----------------------------------------------------------------------------------------
# reading
# ----------------------------------------------------------------------------------------
@dataclass
class Pose:
    """One observation: what the robot commanded and what the cameras saw, plus ground truth."""

    index: int
    joints_rad: np.ndarray
    """(dof,) commanded joint angles."""
    points_m: np.ndarray
    """(N, 3) fused cloud, world metres."""
    normals: np.ndarray
    """(N, 3) unit outward normals."""
    ee_m: np.ndarray
    """(3,) end-effector point, world metres (NaN when unknown). Ground truth."""
    T_world_link: np.ndarray | None
    """(L, 4, 4) link frames, or None when unknown. Ground truth."""


class Dataset:
    """A selfmodel dataset folder (see the module docstring for the layout)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.manifest = read_manifest(self.path)
        self._shards = list_shards(self.path)
        n = covered_prefix(self._shards)
        if n == 0:
            raise SelfModelError(f"dataset {self.path} holds no poses yet")
        self._shards = [s for s in self._shards if s[1] <= n]
        self._starts = [s for s, _, _ in self._shards]
        self._n = n
        self._cache: dict[tuple[int, str], np.ndarray | None] = {}
        self.normalizer = Normalizer.from_dict(self.manifest["normalizer"])
        self._quant = Quantizer(self.normalizer.bounds_min_m, self.normalizer.bounds_max_m)
        self.robot_spec: RobotSpec = spec_from_record(self.manifest["robot"])
        self._robot: Robot | None = None
        self._split: dict[str, np.ndarray] | None = None
        self._joints: np.ndarray | None = None
        self._verify_layout()
        bad = ~np.isfinite(self.joints_rad).all(axis=1)
        if bad.any():
            more = f" (and {int(bad.sum()) - 1} more poses)" if bad.sum() > 1 else ""
            raise SelfModelError(f"dataset {self.path} is corrupted: the joint angles of pose {int(np.argmax(bad))}{more} "
                                 "contain NaN or infinity")

    def _expected_files(self, poses: int) -> dict[str, tuple[tuple[int, ...], bool]]:
        """Every shard file (by stem) of a shard of ``poses`` poses: (shape, required)."""
        P, N = poses, self.points_per_pose
        return {
            "joints_rad": ((P, self.dof), True),
            "points_q": ((P, N, 3), True),
            "normals_q": ((P, N, 3), True),
            "n_voxels": ((P,), True),
            "ee_m": ((P, 3), True),
            "T_world_link": ((P, len(self.link_names), 4, 4), False),
            "camera": ((P, N), False),
        }

    def _verify_layout(self) -> None:
        """Check that every shard file exists and that its dtype, shape and size on disk are
        the manifest's (reads the .npy headers, not the data)."""
        for s, e, d in self._shards:
            for stem, (shape, required) in self._expected_files(e - s).items():
                f = d / f"{stem}.npy"
                if not f.exists():
                    if required:
                        raise SelfModelError(f"dataset shard {d} lacks {f.name}")
                    continue
                try:
                    a = np.load(f, mmap_mode="r", allow_pickle=False)
                    got_shape, got_dtype, end = a.shape, a.dtype, a.offset + a.nbytes
                    del a
                except (ValueError, OSError, EOFError) as err:
                    raise SelfModelError(f"unreadable or truncated dataset file {f}: {err}") from None
                if got_dtype != STORED_DTYPES[stem] or got_shape != shape:
                    raise SelfModelError(f"dataset file {f} holds {got_dtype} {got_shape}; the manifest implies "
                                         f"{np.dtype(STORED_DTYPES[stem])} {shape}")
                size = f.stat().st_size
                if size != end:
                    raise SelfModelError(f"dataset file {f} is {size} bytes; its header implies {end}")

    def verify_checksums(self) -> dict:
        """Recompute the sha256 of every shard file and compare with the shard's
        ``sha256.json`` (written at collection). Returns ``{"shards", "verified_shards",
        "files", "without_checksums": [shard names], "mismatches": [shard/file]}``."""
        out = {"shards": len(self._shards), "verified_shards": 0, "files": 0, "without_checksums": [], "mismatches": []}
        for _, _, d in self._shards:
            f = d / CHECKSUMS
            if not f.exists():
                out["without_checksums"].append(d.name)
                continue
            try:
                rec = json.loads(f.read_text())
                sums = rec["sha256"] if rec.get("format") == CHECKSUM_FORMAT else None
            except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, AttributeError):
                sums = None
            if not isinstance(sums, dict):
                out["mismatches"].append(f"{d.name}/{CHECKSUMS} (unreadable)")
                continue
            on_disk = {p.name for p in d.iterdir() if p.name != CHECKSUMS}
            for name in sorted(on_disk | set(sums)):
                if name not in sums:
                    out["mismatches"].append(f"{d.name}/{name} (not in {CHECKSUMS})")
                elif name not in on_disk:
                    out["mismatches"].append(f"{d.name}/{name} (missing)")
                elif _sha256_file(d / name) != sums[name]:
                    out["mismatches"].append(f"{d.name}/{name}")
                out["files"] += 1
            out["verified_shards"] += 1
        return out

    # ----- metadata -----------------------------------------------------------------------
    def __len__(self) -> int:
        return self._n

    @property
    def dof(self) -> int:
        return len(self.robot_spec.active_joints)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.robot_spec.active_joints

    @property
    def link_names(self) -> list[str]:
        return list(self.manifest["link_names"])

    @property
    def bounds_m(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.normalizer.bounds_min_m), np.asarray(self.normalizer.bounds_max_m)

    @property
    def points_per_pose(self) -> int:
        return int(self.manifest["points_per_pose"])

    @property
    def seed(self) -> int:
        return int(self.manifest["seed"])

    @property
    def robot(self) -> Robot:
        """The robot in PyBullet (ground truth; loaded on first use)."""
        if self._robot is None:
            self._robot = Robot(self.robot_spec)
        return self._robot

    @property
    def split(self) -> dict[str, np.ndarray]:
        """Pose indices of the stored 90 / 5 / 5 split (restricted to the poses present)."""
        if self._split is None:
            sp = self.path / SPLIT
            if sp.exists():
                try:
                    d = json.loads(sp.read_text())
                    self._split = {k: np.asarray([i for i in d[k] if i < self._n], dtype=np.int64) for k in ("train", "val", "test")}
                except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
                    raise SelfModelError(f"cannot read {sp}: {e}") from None
            else:
                self._split = {k: np.asarray(v, np.int64) for k, v in make_split(self._n, self.seed).items()}
        return self._split

    # ----- arrays -------------------------------------------------------------------------
    def _array(self, shard: int, field: str) -> np.ndarray | None:
        """The raw (memory-mapped, possibly quantized) array of one shard."""
        key = (shard, field)
        if key not in self._cache:
            stem = QUANTIZED[field][0] if field in QUANTIZED else field
            f = self._shards[shard][2] / f"{stem}.npy"
            if not f.exists():
                if field in OPTIONAL_FIELDS:
                    self._cache[key] = None
                    return None
                raise SelfModelError(f"dataset shard {f.parent} lacks {f.name}")
            try:
                a = np.load(f, mmap_mode="r", allow_pickle=False)
            except (ValueError, OSError) as e:
                raise SelfModelError(f"unreadable or truncated dataset file {f}: {e}") from None
            s, e, _ = self._shards[shard]
            if len(a) != e - s:
                raise SelfModelError(f"dataset file {f} holds {len(a)} poses, expected {e - s}")
            self._cache[key] = a
        return self._cache[key]

    def _locate(self, i: int) -> tuple[int, int]:
        if not isinstance(i, (int, np.integer)):
            raise TypeError("pose index must be an integer")
        if i < 0:
            i += self._n
        if not 0 <= i < self._n:
            raise IndexError(f"pose {i} is out of range for a dataset of {self._n} poses")
        k = bisect_right(self._starts, int(i)) - 1
        return k, int(i) - self._starts[k]

    def __getitem__(self, i: int) -> Pose:
        k, r = self._locate(i)
        T = self._array(k, "T_world_link")
        return Pose(
            index=int(i) % self._n,
            joints_rad=np.array(self._array(k, "joints_rad")[r]),
            points_m=self._quant.decode_points(self._array(k, "points_m")[r]),
            normals=self._quant.decode_normals(self._array(k, "normals")[r]),
            ee_m=np.array(self._array(k, "ee_m")[r]),
            T_world_link=None if T is None else np.array(T[r], dtype=np.float64),
        )

    def gather(self, field: str, indices, dtype=np.float64) -> np.ndarray:
        """Stack ``field`` of the given poses, vectorized per shard: e.g.
        ``gather("points_m", idx)`` -> (len(idx), N, 3). Points and normals come decoded as
        ``dtype``; other fields keep their stored type."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if len(idx) and (idx.min() < 0 or idx.max() >= self._n):
            raise IndexError(f"pose indices out of range for a dataset of {self._n} poses")
        shard_of = np.searchsorted(np.asarray(self._starts), idx, side="right") - 1
        out = None
        for k in np.unique(shard_of):
            a = self._array(int(k), field)
            if a is None:
                raise SelfModelError(f"dataset {self.path} has no {field}")
            sel = np.flatnonzero(shard_of == k)
            block = a[idx[sel] - self._starts[k]]
            if out is None:
                out = np.empty((len(idx),) + a.shape[1:], dtype=a.dtype)
            out[sel] = block
        if out is None:
            a = self._array(0, field)
            out = np.empty((0,) + a.shape[1:], dtype=a.dtype)
        if field == "points_m":
            return self._quant.decode_points(out, dtype)
        if field == "normals":
            return self._quant.decode_normals(out, dtype)
        return out

    @property
    def joints_rad(self) -> np.ndarray:
        """(n, dof) commanded joint angles of every pose."""
        if self._joints is None:
            self._joints = self.gather("joints_rad", np.arange(self._n))
        return self._joints

    @property
    def has_link_transforms(self) -> bool:
        return self._array(0, "T_world_link") is not None

    @property
    def has_camera_ids(self) -> bool:
        """Every shard records which rig camera saw each point."""
        return len(self._shards) > 0 and all(self._array(k, "camera") is not None for k in range(len(self._shards)))

    # ----- export -------------------------------------------------------------------------
    def export_ply(self, i: int, path: str | os.PathLike) -> Path:
        """Write pose ``i``'s cloud with normals as a binary PLY file."""
        p = self[i]
        return write_ply(path, p.points_m, p.normals)

    def summary(self) -> dict:
        nv = self.gather("n_voxels", np.arange(self._n))
        sizes = sum(f.stat().st_size for _, _, d in self._shards for f in d.iterdir())
        sp = self.split
        return {
            "path": str(self.path),
            "robot": self.robot_spec.name,
            "dof": self.dof,
            "joints": list(self.joint_names),
            "poses": self._n,
            "points_per_pose": self.points_per_pose,
            "split": {k: int(len(v)) for k, v in sp.items()},
            "bounds_m": [list(map(float, b)) for b in self.bounds_m],
            "source": self.manifest.get("source", "sim"),
            "noise": bool(self.manifest.get("rig", {}).get("noise", {}).get("enabled", False)),
            "voxels_observed_mean": float(nv.mean()),
            "bytes_on_disk": int(sizes),
            "bytes_per_pose": float(sizes / self._n),
            "has_link_transforms": self.has_link_transforms,
        }
