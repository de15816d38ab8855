"""The PCA basis that compresses per-point features (384 -> 64): fitted once, versioned, stored with the map.

A basis is the artefact `<pca_dir>/<version>.npz` (mean, components, explained variance, the feature
backend it belongs to); its version is `<backend>-<C>to<D>-<sha256 of the arrays, 12 hex>`, so the same
basis always has the same name and a changed one never reuses it. `<pca_dir>/current-<backend>.txt`
names the basis new traversals of that backend use, so all layers of a map share one basis. Writes are
atomic (temporary file + rename).

Notation:
    N: feature samples.
    C: input feature width.
    D: output descriptor width.
"""

from __future__ import annotations

import hashlib
import io
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from priormap.errors import InvalidArgument, NotFound
from priormap.typing import NDArrayF32, NDArrayF64

_VERSION = re.compile(r"^[a-z0-9-]+-\d+to\d+-[0-9a-f]{12}$")


@dataclass(frozen=True, eq=False)
class PcaBasis:
    """A fitted basis.

    Attributes:
        version: content-derived name.
        feature_backend: the backend whose features it compresses.
        mean: (C,) float64.
        components: (D, C) float64, orthonormal rows by decreasing variance.
        explained_variance: (D,) float64.
        num_samples: N it was fitted on.
    """

    version: str
    feature_backend: str
    mean: NDArrayF64
    components: NDArrayF64
    explained_variance: NDArrayF64
    num_samples: int

    @property
    def in_dim(self) -> int:
        """C."""
        return int(self.components.shape[1])

    @property
    def out_dim(self) -> int:
        """D."""
        return int(self.components.shape[0])

    def project(self, features: NDArrayF32) -> NDArrayF32:
        """(N, C) -> (N, D) float32."""
        if features.ndim != 2 or features.shape[1] != self.in_dim:
            raise InvalidArgument("features", f"expected (N, {self.in_dim}), got {features.shape}")
        out: NDArrayF32 = ((features.astype(np.float64) - self.mean) @ self.components.T).astype(np.float32)
        return out


def _version(backend: str, mean: NDArrayF64, components: NDArrayF64) -> str:
    digest = hashlib.sha256(mean.tobytes() + components.tobytes()).hexdigest()[:12]
    return f"{backend}-{components.shape[1]}to{components.shape[0]}-{digest}"


def fit_pca(features: NDArrayF32, out_dim: int, feature_backend: str) -> PcaBasis:
    """Fit a basis on (N, C) samples (eigen-decomposition of the covariance; signs fixed deterministically).

    Raises:
        InvalidArgument: fewer samples than `out_dim + 1`, or `out_dim > C`.
    """
    n, c = features.shape
    if out_dim > c or n <= out_dim:
        raise InvalidArgument("pca", f"cannot fit {out_dim} components on {n} samples of width {c}")
    x = features.astype(np.float64)
    mean = x.mean(axis=0)
    cov = np.cov(x - mean, rowvar=False)  # (C, C)
    values, vectors = np.linalg.eigh(cov)
    order = np.argsort(values)[::-1][:out_dim]
    components = vectors[:, order].T.copy()  # (D, C)
    flip = np.sign(components[np.arange(out_dim), np.argmax(np.abs(components), axis=1)])
    components *= flip[:, None]
    backend = re.sub(r"[^a-z0-9]+", "-", feature_backend.lower()).strip("-")
    return PcaBasis(
        _version(backend, mean, components),
        feature_backend,
        mean,
        components,
        np.clip(values[order], 0, None),
        n,
    )


class PcaStore:
    """Versioned bases in one directory."""

    def __init__(self, directory: Path | str) -> None:
        self.directory = Path(directory)

    def path(self, version: str) -> Path:
        """File of a version (validated: no path tricks)."""
        if not _VERSION.match(version):
            raise InvalidArgument("pca_basis_version", f"{version!r} is not a basis version")
        return self.directory / f"{version}.npz"

    def _atomic_write(self, path: Path, data: bytes) -> None:
        self.directory.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=self.directory, prefix=".tmp-")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    def save(self, basis: PcaBasis, make_current: bool = True) -> Path:
        """Store a basis (same content, same file) and optionally make it the backend's current one."""
        path = self.path(basis.version)
        if not path.exists():
            buf = io.BytesIO()
            np.savez(
                buf,
                mean=basis.mean,
                components=basis.components,
                explained_variance=basis.explained_variance,
                num_samples=np.int64(basis.num_samples),
                feature_backend=np.array(basis.feature_backend),
            )
            self._atomic_write(path, buf.getvalue())
        if make_current:
            self._atomic_write(
                self.directory / f"current-{basis.feature_backend}.txt", basis.version.encode()
            )
        return path

    def load(self, version: str) -> PcaBasis:
        """A stored basis; its content must still hash to its version."""
        path = self.path(version)
        if not path.is_file():
            raise NotFound("pca_basis_version", f"{version} is not in {self.directory}")
        with np.load(path) as data:
            basis = PcaBasis(
                version,
                str(data["feature_backend"]),
                data["mean"],
                data["components"],
                data["explained_variance"],
                int(data["num_samples"]),
            )
        if not version.endswith(_version("x", basis.mean, basis.components).rsplit("-", 1)[1]):
            raise InvalidArgument(str(path), "content does not match its version (corrupt basis)")
        return basis

    def current(self, feature_backend: str) -> PcaBasis | None:
        """The basis new traversals of a backend use, or None when none was fitted yet."""
        marker = self.directory / f"current-{feature_backend}.txt"
        if not marker.is_file():
            return None
        return self.load(marker.read_text().strip())
