"""Research probe of docs/training.md (the rotation ladder): dense object coordinates on zoom-in crops, rotation by PnP (rows P2, P4, P5).

Kept as it ran, outside the library, so that its rows can be rerun: from the repository root,
``python docs/ladder/probe2.py --data DATASET ...`` with the flags given in docs/training.md. The library's
``python -m caret rotation-ladder`` is the maintained version of the same experiment (caret.crops,
caret.crop_rotation, caret.ladder).
"""
import argparse, json, math, time, sys
from pathlib import Path  # noqa: E401
import numpy as np, torch, torch.nn as nn, torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from caret.dataset import FrameStore
from caret.rotations import sixd_to_matrix, geodesic_angle
from caret.runtime import autocast

p = argparse.ArgumentParser()
p.add_argument("--data", default="/tmp/d/caret")
p.add_argument("--train-split", default="train")
p.add_argument("--frames", type=int, default=2000)
p.add_argument("--seconds", type=float, default=300)
p.add_argument("--batch", type=int, default=64)
p.add_argument("--lr", type=float, default=1e-3)
p.add_argument("--crop", type=int, default=64)
p.add_argument("--width", type=int, default=32)
p.add_argument("--allo", type=int, default=1)
p.add_argument("--inplane", type=float, default=180.0)  # degrees of in-plane rotation augmentation
p.add_argument("--jitter", type=int, default=1)
p.add_argument("--dense", type=float, default=1.0)
p.add_argument("--rot", type=float, default=0.0)  # weight of the direct rotation loss
p.add_argument("--dres", type=int, default=32)
p.add_argument("--overfit", type=int, default=0)  # use only this many training objects
p.add_argument("--min-visib", type=float, default=0.3)
p.add_argument("--seed", type=int, default=0)
p.add_argument("--masked", type=int, default=0)  # 1: zero the background, 4th channel = mask
p.add_argument("--out", default="/tmp/probe/run.json")
p.add_argument("--eval-every", type=float, default=60)
args = p.parse_args()
torch.manual_seed(args.seed)
torch.set_num_threads(2)


def load(split, limit):
    st = FrameStore(args.data, split)
    n = min(limit, len(st))
    rgb = np.zeros((n, 256, 256, 3), np.uint8)
    depth = np.zeros((n, 256, 256), np.float32)
    inst = np.zeros((n, 256, 256), np.int8)
    objs = []
    for i in range(n):
        rgb[i] = st.rgb(i); depth[i] = st.depth(i); inst[i] = st.instance_mask(i)
        K = st.K(i)
        for j, a in enumerate(st.annotations(i)):
            m = st.models[a.obj_id]
            if a.visib_fract < args.min_visib:
                continue
            objs.append(dict(frame=i, j=j, cls=m.class_id - 1, T=a.T_cam_obj, d=m.diameter, K=K, box=a.bbox_visib,
                             sym=m.symmetric, obj=a.obj_id))
    pts = {k: torch.as_tensor(v.points[:256]) for k, v in st.models.items()}
    info = json.load(open(Path(args.data) / "models" / "models_info.json"))
    for o in objs:
        sc = info[str(o["obj"])].get("symmetries_continuous")
        o["axis"] = np.asarray(sc[0]["axis"], np.float32) if sc else np.array([0, 0, 1], np.float32)
    return dict(rgb=torch.from_numpy(rgb), depth=torch.from_numpy(depth), inst=torch.from_numpy(inst), objs=objs, pts=pts, models=st.models)


t0 = time.time()
train = load(args.train_split, args.frames)
test = load("test_known", 200)
print(f"loaded {len(train['objs'])} train objects, {len(test['objs'])} test in {time.time()-t0:.0f}s", flush=True)
if args.overfit:
    train["objs"] = train["objs"][: args.overfit]


def stack(data, idx):
    o = [data["objs"][i] for i in idx]
    return dict(
        frame=torch.tensor([x["frame"] for x in o]), j=torch.tensor([x["j"] for x in o]), cls=torch.tensor([x["cls"] for x in o]),
        T=torch.tensor(np.stack([x["T"] for x in o]), dtype=torch.float32), d=torch.tensor([x["d"] for x in o], dtype=torch.float32),
        K=torch.tensor(np.stack([x["K"] for x in o]), dtype=torch.float32), box=torch.tensor([x["box"] for x in o], dtype=torch.float32),
        sym=torch.tensor([x["sym"] for x in o]), axis=torch.tensor(np.stack([x["axis"] for x in o])), pts=torch.stack([data["pts"][x["obj"]] for x in o]),
    )


def ray_to_axis(c, K):
    """(B,2) pixels -> (B,3,3) rotation R_a_c taking the ray through c to the optical axis."""
    d = torch.cat([(c - K[:, :2, 2]) / torch.stack([K[:, 0, 0], K[:, 1, 1]], -1), torch.ones_like(c[:, :1])], -1)
    d = d / d.norm(dim=-1, keepdim=True)
    z = torch.tensor([0.0, 0.0, 1.0]).expand_as(d)
    axis = torch.cross(d, z, dim=-1)
    s = axis.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    angle = torch.atan2(s, (d * z).sum(-1, keepdim=True))
    from caret.rotations import axis_angle_to_matrix
    return axis_angle_to_matrix(axis / s * angle)


def rot_z(theta):
    c, s = torch.cos(theta), torch.sin(theta)
    R = torch.zeros(theta.shape + (3, 3)); R[..., 0, 0] = c; R[..., 0, 1] = -s; R[..., 1, 0] = s; R[..., 1, 1] = c; R[..., 2, 2] = 1
    return R


def crops(data, b, gen, augment):
    B = len(b["frame"])
    x, y, w, h = b["box"].unbind(-1)
    centre = torch.stack([x + (w - 1) / 2, y + (h - 1) / 2], -1)
    size = torch.maximum(w, h) * 1.5
    theta = torch.zeros(B)
    if augment and args.jitter:
        centre = centre + (torch.rand(B, 2, generator=gen) - 0.5) * 0.5 * torch.stack([w, h], -1)
        size = size * (0.75 + 0.5 * torch.rand(B, generator=gen))
    if augment and args.inplane > 0:
        theta = (torch.rand(B, generator=gen) * 2 - 1) * math.radians(args.inplane)
    S = args.crop
    R_a_c = ray_to_axis(centre, b["K"]) if args.allo else torch.eye(3).expand(B, 3, 3)
    R_v_c = rot_z(-theta) @ R_a_c  # the virtual crop camera's rotation from the real camera
    K = b["K"]
    f_v = K[:, 0, 0] * S / size  # (B,) virtual focal
    a = torch.arange(S, dtype=torch.float32) - (S - 1) / 2
    qy, qx = torch.meshgrid(a, a, indexing="ij")
    rays = torch.stack([qx.reshape(-1), qy.reshape(-1), torch.ones(S * S)], -1)  # (S*S, 3)
    rays = torch.cat([rays[None, :, :2] / f_v[:, None, None], rays[None, :, 2:].expand(B, -1, -1)], -1)
    if args.allo:
        rc = rays @ R_v_c  # row form of R_c_v @ r  (R_c_v = R_v_c^T)
    else:  # plain affine crop: rotate in the image plane only
        rc = rays @ rot_z(-theta)
        rc = torch.cat([rc[..., :2] + ((centre - K[:, :2, 2]) / K[:, 0, 0][:, None])[:, None], rc[..., 2:]], -1)
    pix = rc[..., :2] / rc[..., 2:] * torch.stack([K[:, 0, 0], K[:, 1, 1]], -1)[:, None] + K[:, None, :2, 2]
    grid = ((pix + 0.5) / 256 * 2 - 1).reshape(B, S, S, 2)
    img = data["rgb"][b["frame"]].permute(0, 3, 1, 2).float() / 255
    out = F.grid_sample(img, grid, mode="bilinear", align_corners=False)
    if args.masked:
        own = (data["inst"][b["frame"]] == b["j"][:, None, None]).float()[:, None]
        mk = F.grid_sample(own, grid, mode="bilinear", align_corners=False)
        out = torch.cat([out * mk, mk], 1)
    R = b["T"][:, :3, :3]
    R_target = R_v_c @ R  # rotation the crop shows
    back = R_a_c.transpose(1, 2) @ rot_z(theta)  # R_cam = back @ R_crop
    D = args.dres
    a = torch.arange(D, dtype=torch.float32) - (D - 1) / 2
    qy, qx = torch.meshgrid(a, a, indexing="ij")
    fd = f_v * D / S
    r = torch.stack([qx.reshape(-1), qy.reshape(-1), torch.ones(D * D)], -1)
    r = torch.cat([r[None, :, :2] / fd[:, None, None], r[None, :, 2:].expand(B, -1, -1)], -1)
    rcd = r @ R_v_c
    pixd = rcd[..., :2] / rcd[..., 2:] * torch.stack([K[:, 0, 0], K[:, 1, 1]], -1)[:, None] + K[:, None, :2, 2]
    gd = ((pixd + 0.5) / 256 * 2 - 1).reshape(B, D, D, 2)
    dep = F.grid_sample(data["depth"][b["frame"]][:, None], gd, mode="nearest", align_corners=False)[:, 0].reshape(B, -1)
    ins = F.grid_sample(data["inst"][b["frame"]][:, None].float(), gd, mode="nearest", align_corners=False)[:, 0].reshape(B, -1)
    xc = torch.stack([(pixd[..., 0] - K[:, None, 0, 2]) / K[:, None, 0, 0], (pixd[..., 1] - K[:, None, 1, 2]) / K[:, None, 1, 1], torch.ones_like(dep)], -1) * dep[..., None]
    xo = (xc - b["T"][:, None, :3, 3]) @ R
    m = (ins == b["j"][:, None].float()) & (dep > 0)
    Kd = torch.zeros(B, 3, 3); Kd[:, 0, 0] = fd; Kd[:, 1, 1] = fd; Kd[:, :2, 2] = (D - 1) / 2; Kd[:, 2, 2] = 1
    extra = dict(nocs=(xo / b["d"][:, None, None]).reshape(B, D, D, 3).permute(0, 3, 1, 2), mask=m.reshape(B, D, D), Kd=Kd)
    return out, R_target, back, extra


def bn(c):
    return nn.BatchNorm2d(c)


class Block(nn.Module):
    def __init__(s, cin, cout, stride):
        super().__init__()
        s.c1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False); s.b1 = bn(cout)
        s.c2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False); s.b2 = bn(cout)
        s.sc = nn.Identity() if stride == 1 and cin == cout else nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), bn(cout))

    def forward(s, x):
        return F.relu(s.b2(s.c2(F.relu(s.b1(s.c1(x))))) + s.sc(x))


class Net(nn.Module):
    def __init__(s, w):
        super().__init__()
        s.stem = nn.Sequential(nn.Conv2d(3 + args.masked, w, 3, 1, 1, bias=False), bn(w), nn.ReLU())
        s.s1 = nn.Sequential(Block(w, w, 2), Block(w, w, 1))          # 32
        s.s2 = nn.Sequential(Block(w, 2 * w, 2), Block(2 * w, 2 * w, 1))  # 16
        s.s3 = nn.Sequential(Block(2 * w, 4 * w, 2), Block(4 * w, 4 * w, 1))  # 8
        s.s4 = nn.Sequential(Block(4 * w, 8 * w, 2), Block(8 * w, 8 * w, 1))  # 4
        s.head = nn.Sequential(nn.Flatten(), nn.Linear(8 * w * 16, 256), nn.ReLU(), nn.Linear(256, 4 * 6))
        s.u3 = nn.Sequential(nn.Conv2d(8 * w + 4 * w, 4 * w, 3, 1, 1, bias=False), bn(4 * w), nn.ReLU())
        s.u2 = nn.Sequential(nn.Conv2d(4 * w + 2 * w, 2 * w, 3, 1, 1, bias=False), bn(2 * w), nn.ReLU())
        s.u1 = nn.Sequential(nn.Conv2d(2 * w + w, 2 * w, 3, 1, 1, bias=False), bn(2 * w), nn.ReLU())
        s.dout = nn.Conv2d(2 * w, 4 * 4, 1)

    def forward(s, x, cls):
        f1 = s.s1(s.stem(x)); f2 = s.s2(f1); f3 = s.s3(f2); f4 = s.s4(f3)
        out = s.head(f4).float().reshape(-1, 4, 6)[torch.arange(len(cls)), cls]
        R = sixd_to_matrix(out)
        dense = None
        if args.dense > 0:
            u = s.u3(torch.cat([F.interpolate(f4, scale_factor=2), f3], 1))
            u = s.u2(torch.cat([F.interpolate(u, scale_factor=2), f2], 1))
            u = s.u1(torch.cat([F.interpolate(u, scale_factor=2), f1], 1))
            dense = s.dout(u).float().reshape(-1, 4, 4, *f1.shape[-2:])[torch.arange(len(cls)), cls]  # (B,4,32,32)
        return R, dense


def point_loss(R, Rt, pts, d, sym):
    a = pts @ R.transpose(1, 2); b = pts @ Rt.transpose(1, 2)
    plain = (a - b).norm(dim=-1).mean(-1)
    nn_ = torch.cdist(b, a).amin(-1).mean(-1)
    return (torch.where(sym, nn_, plain) / d).mean()


import cv2
def pnp_rotations(dense, Kd, d, fallback):
    out = fallback.clone()
    D = dense.shape[-1]
    jj, ii = np.meshgrid(np.arange(D), np.arange(D))
    uv_all = np.stack([jj, ii], -1).reshape(-1, 2).astype(np.float64)
    for k in range(len(dense)):
        m = (dense[k, 3] > 0).flatten().numpy()
        if m.sum() < 6:
            continue
        X = (dense[k, :3].reshape(3, -1).T.numpy()[m] * float(d[k])).astype(np.float64)
        ok, rvec, tvec, inl = cv2.solvePnPRansac(X, uv_all[m], Kd[k].numpy().astype(np.float64), None, reprojectionError=1.5, iterationsCount=100, flags=cv2.SOLVEPNP_EPNP)
        if ok:
            out[k] = torch.from_numpy(cv2.Rodrigues(rvec)[0]).float()
    return out


WHICH = 'direct'
def errors(data, model, gen):
    model.eval()
    out = {}
    idx_all = torch.arange(len(data["objs"]))
    res = []
    with torch.no_grad():
        for k in range(0, len(idx_all), 256):
            b = stack(data, idx_all[k:k + 256].tolist())
            img, Rt, back, ex = crops(data, b, gen, False)
            with autocast("cpu", "auto"):
                R, dense = model(img.contiguous(memory_format=torch.channels_last), b["cls"])
            if args.rot == 0 or WHICH == "pnp":
                R = pnp_rotations(dense, ex["Kd"], b["d"], R)
            Rc = back @ R; Rg = b["T"][:, :3, :3]
            ang = torch.rad2deg(geodesic_angle(Rc.double(), Rg.double()))
            a = b["axis"].double()[..., None]
            ax = torch.rad2deg(torch.acos(((Rc.double() @ a)[..., 0] * (Rg.double() @ a)[..., 0]).sum(-1).clamp(-1, 1)))
            res.append((b["cls"], torch.where(b["sym"], ax, ang)))
    cls = torch.cat([r[0] for r in res]); e = torch.cat([r[1] for r in res])
    for c, name in enumerate(["drill", "bottle", "camera", "sprayer"]):
        ec = e[cls == c]
        out[name] = [round(float(ec.median()), 1), round(float((ec < 30).double().mean()) * 100), round(float((ec > 150).double().mean()) * 100)]
    model.train()
    return out


model = Net(args.width).to(memory_format=torch.channels_last)
opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)
gen = torch.Generator().manual_seed(args.seed)
egen = torch.Generator().manual_seed(123)
n = len(train["objs"])
seen, step, t_start, last_eval = 0, 0, time.time(), 0
log = []
# a fixed subset of training objects for the "does it fit" column
fit_idx = torch.randperm(n, generator=torch.Generator().manual_seed(7))[:400].tolist()
fit_data = dict(train, objs=[train["objs"][i] for i in fit_idx])
while True:
    el = time.time() - t_start
    frac = min(el / args.seconds, 1.0)
    lr = args.lr * (min(1.0, step / 200)) * 0.5 * (1 + math.cos(math.pi * frac))
    for g in opt.param_groups:
        g["lr"] = lr
    if el - last_eval >= args.eval_every or el >= args.seconds:
        last_eval = el
        WHICH = "direct"
        row = dict(t=round(el), samples=seen, train=errors(fit_data, model, egen), test_known=errors(test, model, egen))
        if args.rot > 0 and args.dense > 0:
            WHICH = "pnp"
            row["test_known_pnp"] = errors(test, model, egen)
        log.append(row); print(json.dumps(row), flush=True)
        if el >= args.seconds:
            break
    idx = torch.randint(0, n, (args.batch,), generator=gen).tolist()
    b = stack(train, idx)
    img, Rt, back, extra = crops(train, b, gen, True)
    with autocast("cpu", "auto"):
        R, dense = model(img.contiguous(memory_format=torch.channels_last), b["cls"])
    loss = args.rot * point_loss(R, Rt, b["pts"], b["d"], b["sym"])
    if dense is not None:
        tgt = extra["nocs"]; m = extra["mask"][:, None].float()
        loss = loss + args.dense * (((dense[:, :3] - tgt).abs() * m).sum() / m.sum().clamp_min(1) / 3
                                    + F.binary_cross_entropy_with_logits(dense[:, 3:], m))
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    seen += args.batch; step += 1
    if step % 100 == 0:
        print(f"step {step} samples {seen} loss {loss.item():.4f} {seen / (time.time() - t_start):.0f}/s", flush=True)
Path(args.out).write_text(json.dumps(dict(args=vars(args), log=log)))
