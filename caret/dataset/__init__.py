"""Datasets on disk in the BOP layout: writing (parallel, resumable, atomic), reading, training targets.

The package's modules follow the data flow: :mod:`~caret.dataset.layout` (the folder, the split settings, the
models and camera files), :mod:`~caret.dataset.writer` (frames rendered and written, :func:`generate`),
:mod:`~caret.dataset.reader` (:class:`FrameStore`, :func:`repair`) and :mod:`~caret.dataset.samples` (training
targets, :class:`PoseDataset`, :class:`MixedDataset`). Their public names are imported here: ``caret.dataset.X``.

Layout of a dataset folder ``DIR`` (BOP's, plus a few caret files that other tools ignore)::

    DIR/dataset.json                  caret: format version and the catalog (which shapes, which frames)
    DIR/categories.json               caret: obj_id -> instance id, category, class id, symmetry, split
    DIR/models/obj_000001.ply         BOP: meshes in millimetres, object (authoring) frame
    DIR/models/models_info.json       BOP: diameter, extents, symmetries_continuous (millimetres)
    DIR/models_points/obj_000001.npy  caret: the network's surface points, metres, object frame
    DIR/camera.json                   BOP: the camera (camera_<split>.json for a split with another one)
    DIR/<split>/split.json            caret: the split's settings (scene config, seed, frame count)
    DIR/<split>/<scene:06d>/rgb/<im:06d>.jpg, depth/<im:06d>.png (uint16, mm = value * depth_scale),
        mask/<im:06d>_<gt:06d>.png (unoccluded), mask_visib/<im:06d>_<gt:06d>.png, segmentation/<im:06d>.png (caret: gt index + 1, 0 elsewhere),
        frame_gt/<im:06d>.json (caret: the frame's annotations, written last: the frame's commit mark),
        scene_gt.json, scene_camera.json, scene_gt_info.json (BOP, assembled from frame_gt/)

Frame ``k`` is image ``k % frames_per_scene`` of scene folder ``k // frames_per_scene``; its content
depends only on ``(seed, k)``, so any number of workers, or machines writing disjoint ranges, produce the
same bytes. Every file is written atomically and a frame counts as written only once its
``frame_gt/<im>.json`` exists, so an interrupted run (even by SIGKILL) leaves each frame complete or
absent, and running the same command again completes what is missing.
"""

from caret.dataset.layout import (
    DEPTH_SCALE,
    FORMAT_VERSION,
    MAX_OBJECT_DISTANCE,
    MODEL_FOLDERS,
    READABLE_VERSIONS,
    SPLITS_OF_INSTANCES,
    DatasetError,
    SplitSpec,
    bop_toolkit_params,
    cache_dir,
    camera_record,
    catalog_instances,
    check_existing,
    frame_location,
    obj_ids_by_instance,
    resumed_scene,
    write_camera,
    write_models,
)
from caret.dataset.reader import (
    FrameAnnotation,
    FrameStore,
    ModelInfo,
    broken_frames,
    repair,
)
from caret.dataset.samples import (
    MixedDataset,
    PoseDataset,
    TargetSizes,
    dense_targets,
    resize_labels,
)
from caret.dataset.writer import (
    RGB_JPEG_QUALITY,
    GenerateReport,
    assemble_scene,
    frame_record,
    generate,
    render_frame_k,
    stale_scene_files,
    write_frame,
)

__all__ = [
    "DEPTH_SCALE",
    "DatasetError",
    "FORMAT_VERSION",
    "FrameAnnotation",
    "FrameStore",
    "GenerateReport",
    "MAX_OBJECT_DISTANCE",
    "MODEL_FOLDERS",
    "MixedDataset",
    "ModelInfo",
    "PoseDataset",
    "READABLE_VERSIONS",
    "RGB_JPEG_QUALITY",
    "SPLITS_OF_INSTANCES",
    "SplitSpec",
    "TargetSizes",
    "assemble_scene",
    "bop_toolkit_params",
    "broken_frames",
    "cache_dir",
    "camera_record",
    "catalog_instances",
    "check_existing",
    "dense_targets",
    "frame_location",
    "frame_record",
    "generate",
    "obj_ids_by_instance",
    "render_frame_k",
    "repair",
    "resize_labels",
    "resumed_scene",
    "stale_scene_files",
    "write_camera",
    "write_frame",
    "write_models",
]
