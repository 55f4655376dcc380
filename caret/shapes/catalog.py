"""The catalog: a fixed, seeded split of instances into train / val / test (families or a mesh folder); distractors."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import pybullet_data

from caret.shapes.core import CATEGORIES, SPLITS, Instance, check_category, check_frames
from caret.shapes.families import make_instance
from caret.shapes.meshes import mesh_folder_instances, mesh_folder_sha1

# ---------------------------------------------------------------------------------------------------------
# catalog: a fixed split of instances


@dataclass(frozen=True)
class Catalog:
    """A fixed split of each family's instances into train / val / test.

    Per category, instance indices ``[0, n_test)`` are the test set, the next ``n_val`` the validation set,
    the next ``n_train`` the training set. Test first: growing ``n_train`` never changes the held-out
    instances, so results with more training shapes stay comparable. The shapes themselves come from
    ``seed``; every split has all four categories.

    With ``meshes`` (a folder with a ``manifest.json``, :func:`load_mesh_folder`) the instances are the user's
    meshes instead, each in the split its manifest entry names (``"split"``, default ``"train"``);
    ``meshes_sha1`` fingerprints the manifest and the files (:func:`mesh_folder_sha1`), so a dataset records
    which meshes it was made of. ``n_train``, ``n_val``, ``n_test`` and ``frames`` are then unused.
    """

    seed: int = 0
    n_train: int = 16
    n_val: int = 4
    n_test: int = 4
    frames: str = "prealigned"
    num_points: int = 1024
    meshes: str = ""
    meshes_sha1: str = ""

    def indices(self, split: str) -> range:
        """The family indices of ``split`` (the same for every category)."""
        if split == "test":
            return range(0, self.n_test)
        if split == "val":
            return range(self.n_test, self.n_test + self.n_val)
        if split == "train":
            return range(self.n_test + self.n_val, self.n_test + self.n_val + self.n_train)
        raise ValueError(f"unknown split {split!r}; choose one of {SPLITS}")

    def instances(self, split: str, category: str | None = None) -> list[Instance]:
        """The instances of ``split``, of one category or (``None``) of all, category by category."""
        categories = CATEGORIES if category is None else (category,)
        for c in categories:
            check_category(c)
        if self.meshes:
            if split not in SPLITS:
                raise ValueError(f"unknown split {split!r}; choose one of {SPLITS}")
            loaded = mesh_folder_instances(self.meshes, self.meshes_sha1, self.num_points, self.seed)
            return [instance for c in categories for instance, s in loaded if instance.category == c and s == split]
        return [
            make_instance(c, i, seed=self.seed, frames=self.frames, num_points=self.num_points)
            for c in categories
            for i in self.indices(split)
        ]

    def split_of(self, instance_id: str) -> str:
        """Which split an instance id (``"drill_007"``) belongs to."""
        if self.meshes:
            for instance, split in mesh_folder_instances(self.meshes, self.meshes_sha1, self.num_points, self.seed):
                if instance.instance_id == instance_id:
                    return split
            raise ValueError(f"{instance_id} is not among the meshes of {self.meshes}")
        category, _, number = instance_id.rpartition("_")
        check_category(category)
        index = int(number)
        for split in SPLITS:
            if index in self.indices(split):
                return split
        raise ValueError(f"{instance_id} is in none of this catalog's splits")


def build_catalog(
    *,
    seed: int = 0,
    n_train: int = 16,
    n_val: int = 4,
    n_test: int = 4,
    frames: str = "prealigned",
    num_points: int = 1024,
    meshes: str | Path | None = None,
) -> Catalog:
    """A :class:`Catalog` (checked arguments; instances are built lazily and memoised).

    ``meshes``: a folder of the user's meshes with a ``manifest.json`` instead of the parametric families; it is
    loaded once here, so that a broken manifest or mesh is reported before anything is written.
    """
    check_frames(frames)
    for name, n in (("n_train", n_train), ("n_val", n_val), ("n_test", n_test)):
        if int(n) < 0:
            raise ValueError(f"{name} must be >= 0, got {n}")
    folder, sha1 = "", ""
    if meshes is not None:
        folder = str(Path(meshes).resolve())
        sha1 = mesh_folder_sha1(folder)
        mesh_folder_instances(folder, sha1, int(num_points), int(seed))
    return Catalog(int(seed), int(n_train), int(n_val), int(n_test), frames, int(num_points), folder, sha1)


@functools.lru_cache(maxsize=64)
def split_instances(
    split: str,
    *,
    seed: int = 0,
    n_train: int = 16,
    n_val: int = 4,
    n_test: int = 4,
    frames: str = "prealigned",
    num_points: int = 1024,
) -> tuple[Instance, ...]:
    """All four categories' instances of one split of :func:`build_catalog`'s catalog (memoised)."""
    catalog = build_catalog(
        seed=seed, n_train=n_train, n_val=n_val, n_test=n_test, frames=frames, num_points=num_points
    )
    return tuple(catalog.instances(split))


# ---------------------------------------------------------------------------------------------------------
# distractors and real meshes


_DISTRACTOR_EXTRAS = ("duck_vhacd.urdf", "teddy_vhacd.urdf", "objects/mug.urdf", "lego/lego.urdf", "jenga/jenga.urdf")


def distractor_paths() -> list[Path]:
    """URDFs of distractor objects from ``pybullet_data``: ``random_urdfs/*/*.urdf`` plus a duck, a teddy,
    a mug, a lego brick and a jenga block (those present), sorted; each checked to exist.

    Raises:
        FileNotFoundError: if ``pybullet_data`` has none of them.
    """

    root = Path(pybullet_data.getDataPath())
    paths = set((root / "random_urdfs").glob("*/*.urdf"))
    paths.update(root / extra for extra in _DISTRACTOR_EXTRAS if (root / extra).is_file())
    paths = sorted(p for p in paths if p.is_file())
    if not paths:
        raise FileNotFoundError(f"no distractor URDFs under {root}; reinstall pybullet (pip install pybullet==3.2.7)")
    return paths
