"""Category mesh families and their instances: drill, bottle, camera, sprayer.

The thesis trained on DeepCPD meshes, which cannot be downloaded here. Each category is therefore a
*parametric family*: a generator that draws proportions and part styles from a seed and assembles the
instance from watertight parts (profiles of revolution, convex lofts, rounded boxes, cylinders) concatenated
into one mesh (no boolean engine). Instances of a family differ the way real products do (a stubby or a long
drill, a waisted or a straight bottle, a DSLR or a rangefinder camera), so a held-out instance is new.

Frames (see ``docs/conventions.md``):

* **design frame** (``design``): shared by all instances of a category. z up, the base on ``z = 0``, and
  the functional direction along ``+x``: the drill's chuck, the camera's lens, the sprayer's nozzle. The
  bottle's axis of symmetry is the design z axis.
* **authoring frame** (``obj``): the origin and axes the instance's "creator" chose; the mesh's vertices are
  expressed in it. Its origin is one of :data:`ORIGINS` (base centre, bounding-box centre, surface
  centroid, all measured in the design frame), drawn per instance from the seed. Its axes depend on
  ``frames``:

  - ``"prealigned"``: the design axes up to a small rotation, a uniformly random axis and an angle uniform
    in ``[0, PREALIGNED_MAX_DEG]`` degrees (as DeepCPD roughly is);
  - ``"permuted"``: a uniformly random one of the 24 signed axis permutations with det +1 (a creator who
    picked "y up" or "x forward");
  - ``"scattered"``: a uniformly random rotation (scipy's ``Rotation.random``): the hardest case, the one
    that makes the canonical module of thesis 4.1.3 necessary.

  ``Instance.T_design_obj`` maps object-frame points into the design frame, ``x_design = T_design_obj @
  x_obj``. The network never sees it: CaRET learns its own ``T_canon_obj`` (eq. 4.2).

The shape of an instance depends only on ``(category, index, seed)``; the authoring origin too; ``frames``
changes only the axes. The same arguments give the same bytes.

Real meshes (DeepCPD, ShapeNet, YCB, ...) load from a folder with a small manifest: :func:`load_mesh_folder`.

The package's modules: :mod:`~caret.shapes.core` (the categories, :class:`Instance`, sampling and checks that every
source shares), :mod:`~caret.shapes.families` (the four families, :func:`make_instance`), :mod:`~caret.shapes.meshes`
(a mesh folder) and :mod:`~caret.shapes.catalog` (:func:`build_catalog`, the split, distractors). Their public names
are imported here: ``caret.shapes.X``.
"""

from caret.shapes.catalog import (
    Catalog,
    build_catalog,
    distractor_paths,
    split_instances,
)
from caret.shapes.core import (
    CATEGORIES,
    DIAMETER_RANGE,
    FRAMES,
    MAX_FACES,
    ORIGINS,
    SPLITS,
    Instance,
    MeshError,
    class_id,
    diameter_of,
    farthest_point_sampling,
)
from caret.shapes.families import (
    PREALIGNED_MAX_DEG,
    SIZE_RANGES,
    make_instance,
)
from caret.shapes.meshes import (
    MANIFEST,
    load_mesh_folder,
    mesh_folder_sha1,
)

__all__ = [
    "CATEGORIES",
    "Catalog",
    "DIAMETER_RANGE",
    "FRAMES",
    "Instance",
    "MANIFEST",
    "MAX_FACES",
    "MeshError",
    "ORIGINS",
    "PREALIGNED_MAX_DEG",
    "SIZE_RANGES",
    "SPLITS",
    "build_catalog",
    "class_id",
    "diameter_of",
    "distractor_paths",
    "farthest_point_sampling",
    "load_mesh_folder",
    "make_instance",
    "mesh_folder_sha1",
    "split_instances",
]
