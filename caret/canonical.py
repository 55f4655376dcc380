"""Learning a category's canonical frame with the CanonicalLoss (thesis 4.1.3-4.1.6, 5.1.2).

Two ways to find ``T_canon_obj`` for the instances of a category, both driven only by
:func:`caret.losses.canonical_loss` (eq. 4.3-4.4, ``SLoss^m`` between every pair of instances) and,
optionally, one origin regulariser (eq. 4.8 or 4.10):

* :func:`fit_canonical_transforms`: one free transform per instance, optimised directly. No network,
  no generalisation: it shows what the loss asks for and where its minimum lies.
* :func:`train_canonical_module`: CaRET's canonical module, a :class:`caret.models.PointNet` signature and
  a :class:`caret.models.CanonicalModule` MLP, trained on some instances (under the thesis's rotational
  point noise, section 4.3) and then applied to held-out instances with :func:`apply_canonical_module`.

**Gauge.** The CanonicalLoss compares instances with each other, so it is exactly invariant to one global
transform ``G`` applied to every instance (``T_canon_obj -> G @ T_canon_obj``): the canonical frame is only
defined up to ``G``. :func:`fit_canonical_transforms` fixes the gauge by default (``fix_first=True``:
instance 0 stays at the identity, so the canonical frame *is* instance 0's authoring frame), and every error
it reports is gauge-free (:func:`frame_disagreement`). With ``fix_first=False`` nothing in the loss pins the
common part of the transforms; the origin regularisers of section 4.1.6 are what keeps the origin on the
object (Fig. 4.5). See :func:`fit_canonical_transforms`'s ``translation_noise`` for how the drift is shown.

**Local minima.** ``SLoss^m`` between two shapes has local minima, e.g. a drill aligned upside down or
front to back (a 180 degree flip). :func:`fit_canonical_transforms` therefore starts every instance from
several rotations (the 24 rotations of the cube, each with the centroids matched) and keeps, per instance,
the start that aligns it best with instance 0 after a short ICP pre-alignment (``starts``); ``starts=1`` is the
plain optimisation from the authoring frames.

Frames follow ``docs/conventions.md``: ``x_canon = T_canon_obj @ x_obj``; points are rows ``(..., N, 3)``,
metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import torch
from torch import Tensor, nn

from caret.augment import rotate_points_noise
from caret.geometry import apply_transform, compose, invert_transform, make_transform
from caret.losses import canonical_loss, origin_centroid_penalty, origin_surface_penalty, shape_match
from caret.models import CanonicalModule, CaretConfig, PointNet
from caret.rotations import cube_rotations, geodesic_angle, get_representation, random_rotations
from caret.runtime import seeded, torch_generator

REGULARISERS = ("surface", "centroid")
"""Origin regularisers: ``"surface"`` (eq. 4.9-4.10, :func:`caret.losses.origin_surface_penalty`) and
``"centroid"`` (eq. 4.8, :func:`caret.losses.origin_centroid_penalty`)."""


def _regulariser(points_canon: Tensor, kind: str | None, threshold: float) -> Tensor:
    """``(B,)`` origin penalties of ``(B, N, 3)`` canonical points (zeros for ``kind=None``)."""
    if kind is None:
        return points_canon.new_zeros(points_canon.shape[0])
    if kind == "surface":
        return origin_surface_penalty(points_canon, threshold)
    if kind == "centroid":
        return origin_centroid_penalty(points_canon, threshold)
    raise ValueError(f"unknown regulariser {kind!r}; choose one of {REGULARISERS} or None")


def origin_distances(points_canon: Tensor) -> tuple[Tensor, Tensor]:
    """How far the canonical origin is from each object.

    Args:
        points_canon: ``(..., N, 3)`` an object's points in the canonical frame, metres.

    Returns:
        ``(min_distance, centroid_distance)``, each ``(...)`` metres: the distance from the origin to the
        closest point (eq. 4.9, not squared) and to the centroid (eq. 4.8, not squared).
    """
    return points_canon.norm(dim=-1).amin(-1), points_canon.mean(-2).norm(dim=-1)


def pairwise_chamfer(points: Tensor) -> Tensor:
    """Mean symmetric Chamfer distance (mean L2, not squared) over all pairs of point sets, float64.

    Args:
        points: ``(B, N, 3)`` point sets in one common frame, metres.

    Returns:
        Scalar, metres: the mean over pairs ``i < j`` of ``(d(i -> j) + d(j -> i)) / 2``, where ``d(a -> b)``
        is the mean distance from a point of ``a`` to its nearest point of ``b``.
    """
    x = points.double()
    i, j = torch.triu_indices(len(x), len(x), offset=1)
    d = torch.cdist(x[i], x[j])  # (P, N, N)
    return ((d.amin(-1).mean(-1) + d.amin(-2).mean(-1)) / 2).mean()


def frame_disagreement(
    T_canon_obj: Tensor, T_ref_obj: Tensor, points: Tensor, *, symmetric: bool = False
) -> tuple[Tensor, Tensor]:
    """How much the learned canonical frames of a set of instances disagree with a known common frame.

    For each pair ``i != j`` the learned transforms imply a map between the instances' reference frames,
    ``D_ij = (T_ref_obj[j] @ T_canon_obj[j]^-1) @ (T_ref_obj[i] @ T_canon_obj[i]^-1)^-1``, which is the
    identity exactly when instances ``i`` and ``j`` are aligned as the reference frame (e.g. the design frame,
    ``Instance.T_design_obj``) aligns them. ``D_ij`` does not change under a global transform of the
    canonical frame, so the error is gauge-free.

    Args:
        T_canon_obj: ``(B, 4, 4)`` learned transforms.
        T_ref_obj: ``(B, 4, 4)`` known object-to-reference transforms.
        points: ``(B, N, 3)`` object-frame points (for the distance).
        symmetric: compare points by nearest neighbours (ADD-S-like; for the bottle, whose rotation about
            its axis is arbitrary) instead of one to one (ADD-like).

    Returns:
        ``(distance, angle)``: the mean over ordered pairs of the ADD (or ADD-S) of ``D_ij`` on instance
        ``i``'s reference-frame points, metres; and the mean geodesic angle of ``D_ij``, radians (only
        meaningful for asymmetric objects).
    """
    T_canon_obj, T_ref_obj, points = T_canon_obj.double(), T_ref_obj.double(), points.double()
    T_ref_canon = compose(T_ref_obj, invert_transform(T_canon_obj))  # (B, 4, 4)
    B = len(T_ref_canon)
    i, j = (idx.flatten() for idx in torch.meshgrid(torch.arange(B), torch.arange(B), indexing="ij"))
    keep = i != j
    i, j = i[keep], j[keep]
    D = compose(T_ref_canon[j], invert_transform(T_ref_canon[i]))
    x = apply_transform(T_ref_obj[i], points[i])
    y = apply_transform(D, x)
    if symmetric:
        dist = torch.cdist(x, y).amin(-1).mean(-1)
    else:
        dist = (y - x).norm(dim=-1).mean(-1)
    eye = torch.eye(3, dtype=D.dtype).expand_as(D[..., :3, :3])
    return dist.mean(), geodesic_angle(D[..., :3, :3], eye).mean()


@dataclass
class FitResult:
    """The outcome of :func:`fit_canonical_transforms`.

    Attributes:
        T_canon_obj: ``(B, 4, 4)`` float32 fitted transforms (instance 0 at the identity with ``fix_first``).
        loss: ``(steps,)`` CanonicalLoss (m^2) before each step, without the regulariser.
        reg: ``(steps,)`` the regulariser's mean penalty (m^2) before each step, unweighted.
        origin_min_distance: ``(steps,)`` mean over instances of the origin's distance to the closest point, m.
        origin_centroid_distance: ``(steps,)`` mean over instances of the origin's distance to the centroid, m.
        alignment_steps: the steps at which ``alignment_error`` was measured.
        alignment_error: gauge-free :func:`frame_disagreement` distances (m) at those steps, if
            ``T_ref_obj`` was given; else empty.
        start_index: ``(B,)`` which of the start rotations each instance began from (0 = its authoring frame).
        final_loss: CanonicalLoss of the returned transforms, m^2.
    """

    T_canon_obj: Tensor
    loss: np.ndarray
    reg: np.ndarray
    origin_min_distance: np.ndarray
    origin_centroid_distance: np.ndarray
    alignment_steps: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    alignment_error: np.ndarray = field(default_factory=lambda: np.zeros(0))
    start_index: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    final_loss: float = float("nan")


def _kabsch(src: Tensor, dst: Tensor) -> tuple[Tensor, Tensor]:
    """The rotation and translation that best map ``src`` onto ``dst`` (least squares), ``(B, N, 3)`` each."""
    cs, cd = src.mean(-2, keepdim=True), dst.mean(-2, keepdim=True)
    H = (src - cs).transpose(-1, -2).double() @ (dst - cd).double()  # (B, 3, 3)
    U, _, Vt = torch.linalg.svd(H)
    d = torch.sign(torch.linalg.det(Vt.transpose(-1, -2) @ U.transpose(-1, -2)))
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
    R = (Vt.transpose(-1, -2) @ D @ U.transpose(-1, -2)).to(src.dtype)
    return R, (cd - cs @ R.transpose(-1, -2))[..., 0, :]


def _best_starts(points: Tensor, starts: int, steps: int, generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """Pre-align every instance to instance 0 from several start rotations; keep the best start of each.

    Returns ``(T_start, index)``: ``(B, 4, 4)`` initial transforms (instance 0 at the identity) and ``(B,)``
    the chosen start of each instance.
    """
    B = len(points)
    if starts == 1 or B == 1:  # the authoring frames themselves
        return torch.eye(4, dtype=points.dtype).repeat(B, 1, 1), torch.zeros(B, dtype=torch.long)
    cube = _cube_rotations_identity_first(points.dtype)
    extra = max(0, starts - len(cube))
    R0 = (
        cube[:starts]
        if extra == 0
        else torch.cat([cube, random_rotations(extra, generator=generator, dtype=points.dtype)])
    )
    K = len(R0)
    c = points.mean(-2)  # (B, 3) centroids
    src = points[1:, None].expand(-1, K, -1, -1).reshape(-1, *points.shape[1:])  # ((B-1) K, N, 3)
    ref = points[0].expand_as(src).contiguous()
    R = R0.repeat(B - 1, 1, 1)
    t = c[0] - (R @ c[1:].repeat_interleave(K, 0)[..., None])[..., 0]
    with torch.no_grad():
        for _ in range(steps):  # ICP: match to the nearest reference point, then the best rigid fit (Kabsch)
            x = apply_transform(make_transform(R, t), src)
            idx = torch.cdist(x, ref).argmin(-1)
            R, t = _kabsch(src, ref.gather(1, idx[..., None].expand(-1, -1, 3)))
        x = apply_transform(make_transform(R, t), src)
        final = (shape_match(x, ref) + shape_match(ref, x)).reshape(B - 1, K)  # both ways: no partial overlaps
        best = final.argmin(-1)
        T = make_transform(R, t).reshape(B - 1, K, 4, 4)[torch.arange(B - 1), best]
    eye = torch.eye(4, dtype=points.dtype)[None]
    return torch.cat([eye, T]), torch.cat([torch.zeros(1, dtype=torch.long), best])


def fit_canonical_transforms(
    points: Tensor,
    categories: Tensor,
    *,
    steps: int,
    lr: float = 0.003,
    rotation: str = "6d",
    beta: float = 1.0,
    regulariser: str | None = "surface",
    reg_weight: float = 0.0,
    reg_threshold: float = 0.02**2,
    fix_first: bool = True,
    starts: int = 24,
    prealign_steps: int = 20,
    anneal: bool = True,
    translation_noise: float = 0.0,
    T_ref_obj: Tensor | None = None,
    symmetric: bool = False,
    eval_every: int = 10,
    seed: int = 0,
) -> FitResult:
    """Optimise one free ``T_canon_obj`` per instance so that the instances agree in the canonical frame.

    Minimises ``beta * CanonicalLoss + reg_weight * mean_i L_reg(T_canon_obj[i] @ points[i])`` with Adam,
    over a rotation representation and a translation per instance (eq. 4.3-4.4 and 4.8 or 4.10).

    Initialisation (see the module docstring): with ``starts > 1`` every instance ``i > 0`` is first
    pre-aligned to instance 0 from ``starts`` rotations (the cube's 24, then random ones), centroids matched,
    by ``prealign_steps`` iterations of ICP (nearest neighbours, then the closed-form best rigid fit); the
    start with the lowest two-way ``SLoss^m`` to instance 0 is kept, and the gradient optimisation refines
    all instances together from there. This avoids the 180 degree
    flips that a single start from the authoring frame often gets stuck in.

    Origin drift (thesis 4.1.6, Fig. 4.5): the loss cannot see a common shift of all instances, so with
    ``fix_first=False`` the canonical origin is free. In a real training run the other loss terms and the
    mini-batch noise kick that free direction around; here ``translation_noise`` models those kicks
    honestly and explicitly: after every step all translations get the *same* Gaussian shift (std
    ``translation_noise`` metres per axis), a move along the direction that the CanonicalLoss is exactly
    flat in. Without a regulariser (``reg_weight=0``) the origin then random-walks away from the objects;
    with one, it stays within about ``sqrt(reg_threshold)`` of them. Adam's per-parameter step sizes add a
    small drift of their own even without the noise.

    Args:
        points: ``(B, N, 3)`` each instance's points in its own authoring frame, metres (a few hundred each).
        categories: ``(B,)`` integer labels; only instances of the same category are compared. The
            pre-alignment assumes one category (mixed categories: pass ``starts=1``).
        steps: optimisation steps.
        lr: Adam's learning rate (translations move about ``lr`` metres per step at most).
        anneal: decay the learning rate to 0 along a cosine (``CosineAnnealingLR``), so that Adam's
            fixed-size steps settle; ``False`` keeps it constant (the drift demonstration, where the
            regulariser must keep pulling until the end).
        rotation: ``"quat"``, ``"6d"`` or ``"9d"``: how each rotation is parametrised.
        beta: weight of the CanonicalLoss (the thesis's beta, eq. 4.20).
        regulariser: ``"surface"`` (eq. 4.10), ``"centroid"`` (eq. 4.8) or ``None``.
        reg_weight: weight of the regulariser (0, the default, switches it off). With ``fix_first`` the origin
            is pinned to instance 0's authoring origin and a regulariser would only pull the other
            instances away from it: use it with ``fix_first=False``, where it is what anchors the origin.
        reg_threshold: the regulariser's threshold ``t``, squared metres (default: 2 cm squared).
        fix_first: keep instance 0 at the identity (fixes the gauge); ``False`` optimises all ``B``.
        starts: start rotations per instance (1: start from the authoring frames).
        prealign_steps: ICP iterations of the pre-alignment from each start.
        translation_noise: std (m) of the common random shift added to all translations after every step.
        T_ref_obj: ``(B, 4, 4)`` optional known common frame (e.g. ``Instance.T_design_obj``) to measure the
            gauge-free alignment error against (:func:`frame_disagreement`).
        symmetric: measure that error ADD-S-like (for the bottle).
        eval_every: measure the alignment error every this many steps (and after the last).
        seed: seeds the random start rotations and the translation noise.

    Returns:
        A :class:`FitResult` with the transforms and the curves.
    """
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    gen = torch_generator(seed)
    points = points.float()
    B = len(points)
    rep = get_representation(rotation)
    T_start, start_index = _best_starts(points, max(1, int(starts)), prealign_steps, gen)
    free = torch.arange(1 if fix_first else 0, B)
    rot = rep.from_matrix(T_start[free, :3, :3]).clone().requires_grad_(True)
    trans = T_start[free, :3, 3].clone().requires_grad_(True)
    opt = torch.optim.Adam([rot, trans], lr=lr, eps=1e-6)  # eps: no full-size steps on a vanishing gradient
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(1, steps)) if anneal else None
    fixed = T_start[:1]

    def transforms() -> Tensor:
        T = make_transform(rep.to_matrix(rot), trans)
        return torch.cat([fixed, T]) if fix_first else T

    curves = {k: [] for k in ("loss", "reg", "min", "centroid")}
    align_steps, align = [], []

    def measure(T: Tensor, step: int) -> None:
        if T_ref_obj is not None:
            align_steps.append(step)
            align.append(float(frame_disagreement(T.detach(), T_ref_obj, points, symmetric=symmetric)[0]))

    for step in range(steps):
        T = transforms()
        canon = apply_transform(T, points)
        loss = canonical_loss(points, T, categories)
        reg = _regulariser(canon, regulariser, reg_threshold).mean()
        with torch.no_grad():
            dmin, dcen = origin_distances(canon)
            curves["loss"].append(float(loss))
            curves["reg"].append(float(reg))
            curves["min"].append(float(dmin.mean()))
            curves["centroid"].append(float(dcen.mean()))
        if step % eval_every == 0:
            measure(T, step)
        opt.zero_grad()
        (beta * loss + reg_weight * reg).backward()
        opt.step()
        if sched is not None:
            sched.step()
        if translation_noise > 0:
            with torch.no_grad():
                trans += translation_noise * torch.randn(3, generator=gen, dtype=trans.dtype)
    with torch.no_grad():
        T = transforms().detach()
        final = float(canonical_loss(points, T, categories))
    measure(T, steps)
    return FitResult(
        T_canon_obj=T,
        loss=np.asarray(curves["loss"]),
        reg=np.asarray(curves["reg"]),
        origin_min_distance=np.asarray(curves["min"]),
        origin_centroid_distance=np.asarray(curves["centroid"]),
        alignment_steps=np.asarray(align_steps, dtype=int),
        alignment_error=np.asarray(align),
        start_index=start_index.numpy(),
        final_loss=final,
    )


# ---------------------------------------------------------------------------------------------------------
# The canonical module: PointNet + MLP, trained on some instances, applied to unseen ones


class CanonicalNet(nn.Module):
    """CaRET's canonical branch on its own: ``(..., N, 3)`` points -> ``(..., 4, 4)`` ``T_canon_obj``.

    A :class:`caret.models.PointNet` shape signature followed by a :class:`caret.models.CanonicalModule`
    (eq. 4.16), which starts at the identity.
    """

    def __init__(self, config: CaretConfig):
        super().__init__()
        self.config = config
        self.pointnet = PointNet(config.point_features)
        self.canonical = CanonicalModule(config)

    def forward(self, points: Tensor) -> Tensor:
        return self.canonical(self.pointnet(points))


def apply_canonical_module(net: CanonicalNet, points: Tensor) -> Tensor:
    """Predict ``T_canon_obj`` for new instances (no gradient; the network is put in eval mode).

    Args:
        net: a trained :class:`CanonicalNet`.
        points: ``(B, N, 3)`` the instances' points in their authoring frames, metres.

    Returns:
        ``(B, 4, 4)`` ``T_canon_obj``.
    """
    net.eval()
    with torch.no_grad():
        return net(points.float())


def cross_canonical_loss(points_a: Tensor, T_a: Tensor, points_b: Tensor, T_b: Tensor) -> Tensor:
    """Mean ``SLoss^m`` (eq. 4.3) from every instance of set ``a`` to every instance of set ``b``.

    Measures whether held-out instances land in the *same* canonical frame as the training ones.

    Args:
        points_a: ``(A, N, 3)`` object-frame points; ``T_a``: ``(A, 4, 4)`` their ``T_canon_obj``.
        points_b: ``(C, M, 3)`` object-frame points; ``T_b``: ``(C, 4, 4)`` their ``T_canon_obj``.

    Returns:
        Scalar, squared metres.
    """
    xa = apply_transform(T_a.float(), points_a.float())
    xb = apply_transform(T_b.float(), points_b.float())
    return shape_match(xa[:, None], xb[None]).mean()


def train_canonical_module(
    instances_points: Tensor,
    categories: Tensor,
    *,
    steps: int,
    lr: float = 1e-3,
    rotation: str = "6d",
    point_noise_deg: float = 15.0,
    batch_points: int = 256,
    beta: float = 1.0,
    regulariser: str | None = "surface",
    reg_weight: float = 1.0,
    reg_threshold: float = 0.02**2,
    config: CaretConfig | None = None,
    eval_points: Tensor | None = None,
    eval_categories: Tensor | None = None,
    eval_every: int = 25,
    seed: int = 0,
) -> tuple[CanonicalNet, dict[str, np.ndarray]]:
    """Train a PointNet + canonical module with the CanonicalLoss on training instances (thesis 4.1.4, 5.1.2).

    Every step uses all training instances: a random subset of ``batch_points`` points of each, rotated by
    the thesis's rotational noise ``T_noise_obj`` (:func:`caret.augment.rotate_points_noise`, 0 to
    ``point_noise_deg`` degrees about a random axis). The network sees the noisy points and predicts
    ``T_canon_noise`` (the thesis's note under eq. 4.19: with noise, it is the noise frame that is mapped);
    the loss is ``beta * CanonicalLoss + reg_weight * L_reg`` on the noisy points. The noise makes the
    PointNet's features vary for one instance, which the thesis found necessary to generalise (5.1.3).

    Args:
        instances_points: ``(B, P, 3)`` training instances' points in their authoring frames, metres.
        categories: ``(B,)`` integer labels.
        steps: optimisation steps.
        lr: Adam's learning rate.
        rotation: the canonical module's rotation representation.
        point_noise_deg: largest rotational noise, degrees (the thesis: 15; 180 covers all of SO(3)).
        batch_points: points per instance and step (at most ``P``).
        beta: weight of the CanonicalLoss.
        regulariser: ``"surface"``, ``"centroid"`` or ``None``; ``reg_weight``, ``reg_threshold`` (m^2) as in
            :func:`fit_canonical_transforms`.
        config: sizes (``point_features``, ``hidden``); default a small ``CaretConfig(point_features=128,
            hidden=128)``. Its ``rotation`` is replaced by ``rotation``.
        eval_points: ``(C, Q, 3)`` optional held-out instances, evaluated (without noise) every
            ``eval_every`` steps; ``eval_categories``: their ``(C,)`` labels.
        seed: seeds the weights (through :func:`caret.runtime.seeded`), the point subsets and the noise.

    Returns:
        ``(net, history)``: the trained :class:`CanonicalNet` (in eval mode) and a dict of arrays: ``loss``
        and ``reg`` per step; with ``eval_points``, ``eval_step``, ``eval_loss`` (the held-out instances'
        CanonicalLoss under the network) and ``eval_identity`` (theirs under the identity, a constant).
    """

    config = replace(config or CaretConfig(point_features=128, hidden=128), rotation=rotation)
    with seeded(seed):
        net = CanonicalNet(config)
    gen = torch_generator(seed)
    points = instances_points.float()
    B, P = points.shape[:2]
    n = min(int(batch_points), P)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    hist: dict[str, list] = {"loss": [], "reg": [], "eval_step": [], "eval_loss": []}
    if eval_points is not None:
        ev_cat = eval_categories if eval_categories is not None else torch.zeros(len(eval_points), dtype=torch.long)
        eye = torch.eye(4).expand(len(eval_points), 4, 4)
        identity_loss = float(canonical_loss(eval_points.float(), eye, ev_cat))

    def evaluate(step: int) -> None:
        if eval_points is None:
            return
        T = apply_canonical_module(net, eval_points)
        hist["eval_step"].append(step)
        hist["eval_loss"].append(float(canonical_loss(eval_points.float(), T, ev_cat)))
        net.train()

    net.train()
    for step in range(steps):
        if step % eval_every == 0:
            evaluate(step)
        idx = torch.rand(B, P, generator=gen).argsort(-1)[:, :n]
        sub = points.gather(1, idx[..., None].expand(-1, -1, 3))
        noisy, _T_noise_obj = rotate_points_noise(sub, max_angle_deg=point_noise_deg, generator=gen)
        T = net(noisy)  # T_canon_noise
        loss = canonical_loss(noisy, T, categories)
        reg = _regulariser(apply_transform(T, noisy), regulariser, reg_threshold).mean()
        opt.zero_grad()
        (beta * loss + reg_weight * reg).backward()
        opt.step()
        hist["loss"].append(loss.item())
        hist["reg"].append(reg.item())
    evaluate(steps)
    net.eval()
    out = {k: np.asarray(v) for k, v in hist.items()}
    if eval_points is not None:
        out["eval_identity"] = np.asarray(identity_loss)
    return net, out


def _cube_rotations_identity_first(dtype: torch.dtype) -> Tensor:
    """:func:`caret.rotations.cube_rotations`, sorted so that the identity (trace 3) is the first start."""
    R = cube_rotations(dtype)
    return R[torch.argsort(-R.diagonal(dim1=-2, dim2=-1).sum(-1), stable=True)]
