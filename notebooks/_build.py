"""Writes the notebooks of this folder from the cell sources below (run it after editing them).

    python notebooks/_build.py

The notebooks are stored without outputs; ``tests/test_notebooks.py`` executes them with small
settings (``JMVPS_NB_SMALL=1``). Each notebook's first code cell holds its parameters.
"""

from __future__ import annotations

from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).resolve().parent

# ----------------------------------------------------------------------------------------------
# quickstart.ipynb

QUICKSTART = [
    ("md", """\
# jmvps quickstart: simulate, reconstruct, look at the result

This notebook runs the whole incremental pipeline (paper Algorithm 1) on a simulated capture:

1. simulate the robotic rig (camera + ring of LEDs on an arm) around a built-in procedural object
   (`jmvps.sim`), with ground truth;
2. reconstruct it view by view with a `jmvps.pipeline.Session` (lights, normals + confidence, depth
   prior, Eq. 3 refinement, registration, TSDF fusion, drift correction, marching cubes);
3. look at the per-view normals, confidence and refined depth, the mesh, and an error map against
   the ground-truth mesh, with the metrics of `jmvps.metrics`.

The command line does the same in one call and writes the files: `jmvps reconstruct --out DIR`."""),
    ("md", """\
## Parameters

With `JMVPS_NB_SMALL=1` (the test suite sets it) everything is small so that the notebook runs in
a few minutes on a 2-core CPU, most of it compiling the pipeline's functions; the result is then
coarse (4 views over 30° of the object, 96x96 pixels). The defaults are those of
`jmvps reconstruct` (36 stops, 250x250 images, 512 TSDF voxels, the shipped networks)."""),
    ("code", """\
import os

SMALL = os.environ.get("JMVPS_NB_SMALL", "0") == "1"

OBJECT = "sculpture"  # a built-in object: "sphere", "sculpture" or "blob"
SEED = 0
NUM_VIEWS = 4 if SMALL else 36
IMAGE_SIZE = (96, 96) if SMALL else (250, 250)  # (H, W)
TSDF_RESOLUTION = 96 if SMALL else 512
NUM_SAMPLES = 2 if SMALL else 10  # MC-dropout samples of the normal network
# The small run takes the capture's ground-truth lights and least-squares normals (two networks
# less to compile) and skips the drift correction; the depth prior is the shipped network in both.
LIGHTS = "ground_truth" if SMALL else "lcnet"
NORMALS = "least_squares" if SMALL else "sparse"
DRIFT = "none" if SMALL else "incremental"
METRIC_SAMPLES = 20_000 if SMALL else 200_000  # points sampled on each mesh for F-score / Chamfer"""),
    ("code", """\
import dataclasses
import time

import matplotlib.pyplot as plt
import numpy as np
from scipy.spatial import cKDTree

from jmvps import metrics, pipeline, sim"""),
    ("md", """\
## 1. Simulate a capture

The same rig as `jmvps simulate`: the focal length scales with the shorter image side so that any
image size has the default field of view."""),
    ("code", """\
defaults = sim.SimConfig()
H, W = IMAGE_SIZE
f = defaults.fx * min(H, W) / min(defaults.image_size)
sim_config = dataclasses.replace(defaults, image_size=(H, W), fx=f, fy=f, cx=(W - 1) / 2.0, cy=(H - 1) / 2.0,
                                 num_stops=NUM_VIEWS)
mesh_gt = sim.make_object(OBJECT, seed=SEED, radius=sim_config.object_radius)
t0 = time.perf_counter()
capture, gt = sim.simulate_capture(mesh_gt, sim_config, seed=SEED, progress=False)
print(f"{len(capture.views)} views x {capture.num_lights} LEDs, {W}x{H} pixels, "
      f"simulated in {time.perf_counter() - t0:.1f} s")"""),
    ("code", """\
def normals_rgb(n):
    \"\"\"Camera-frame normals to RGB (x right = red, y up = green, towards the camera = blue).\"\"\"
    return np.where(np.any(n != 0, -1, keepdims=True), np.clip((n * np.array([1, -1, -1]) + 1) / 2, 0, 1), 0)


view0, gt0 = capture.views[0], gt.views[0]
L = len(view0.images)
fig, axs = plt.subplots(1, L + 2, figsize=(2 * (L + 2), 2.3))
for k in range(L):
    axs[k].imshow(view0.images[k], cmap="gray", vmin=0, vmax=1)
    axs[k].set_title(f"LED {k}")
axs[L].imshow(normals_rgb(gt0.normals))
axs[L].set_title("GT normals")
axs[L + 1].imshow(np.where(gt0.mask, gt0.depth, np.nan))
axs[L + 1].set_title("GT depth")
for a in axs:
    a.axis("off")
plt.show()"""),
    ("md", """\
## 2. Reconstruct, view by view

A `Session` takes the views as they arrive (here from memory; from a capture folder
`jmvps.io.iter_views` yields them). The ground truth given to `process` is used only when
`lights="ground_truth"`. `pipeline.reconstruct(capture, out_dir, config=...)` wraps this loop and
also writes the mesh, poses, pictures and `report.md`."""),
    ("code", """\
config = pipeline.PipelineConfig(lights=LIGHTS, normals_method=NORMALS, num_samples=NUM_SAMPLES, drift=DRIFT,
                                 tsdf_resolution=TSDF_RESOLUTION, seed=SEED)
models = pipeline.load_models(config)
session = pipeline.Session(capture.K, capture.image_size, config, models, led_positions=capture.led_positions)
t_start = time.perf_counter()
for view, view_gt in zip(capture.views, gt.views):
    t0 = time.perf_counter()
    r = session.process(view, view_gt)
    print(f"{r.name}: code {r.code}, pose from {r.source}, fused {r.fused}, {time.perf_counter() - t0:.1f} s "
          "(the first views include compilation)")
mesh = session.finish()
results = session.results
print(f"mesh: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces; "
      f"{sum(r.fused for r in results)}/{len(results)} views fused in {time.perf_counter() - t_start:.1f} s")"""),
    ("md", """\
### Per-view normals, confidence and refined depth

Rows: the estimated normals, their confidence Λ (paper Eq. 3's weight), the refined depth and its
relative error against the ground-truth depth."""),
    ("code", """\
shown = sorted(set(np.linspace(0, len(results) - 1, min(4, len(results))).round().astype(int)))
depth_cm = np.concatenate([results[i].depth[results[i].depth > 0] * 100 for i in shown])
fig, axs = plt.subplots(4, len(shown), figsize=(2.6 * len(shown) + 1, 10), squeeze=False, layout="constrained")
for j, i in enumerate(shown):
    r, g = results[i], gt.views[i]
    m = (r.depth > 0) & g.mask
    rel = np.where(m, np.abs(r.depth - g.depth) / np.where(m, g.depth, 1.0), np.nan)
    axs[0, j].imshow(normals_rgb(r.normals))
    axs[0, j].set_title(r.name)
    im1 = axs[1, j].imshow(np.where(r.depth > 0, r.confidence, np.nan), vmin=0, vmax=1)
    im2 = axs[2, j].imshow(np.where(r.depth > 0, r.depth * 100, np.nan), vmin=depth_cm.min(), vmax=depth_cm.max())
    im3 = axs[3, j].imshow(rel, cmap="magma", vmin=0, vmax=0.05)
for a in axs.ravel():
    a.set_xticks([]), a.set_yticks([])
fig.colorbar(im1, ax=axs[1, :], shrink=0.8, label="confidence Λ")
fig.colorbar(im2, ax=axs[2, :], shrink=0.8, label="depth [cm]")
fig.colorbar(im3, ax=axs[3, :], shrink=0.8, label="|z - z_gt| / z_gt")
for row, label in enumerate(["normals", "confidence", "refined depth", "depth error"]):
    axs[row, 0].set_ylabel(label)
plt.show()"""),
    ("md", """\
## 3. Accuracy against the ground truth

The reconstruction's world frame is the odometry frame of the first stop; like `report.md`, we
align the estimated trajectory to the ground truth (`metrics.pose_errors`) and evaluate the mesh in
that frame. F-score and Chamfer-L1 are computed as on DiLiGenT-MV (points sampled on both meshes,
τ = 0.5 mm, the ground truth limited to what the cameras saw)."""),
    ("code", """\
T_gt = np.stack([v.T_world_cam for v in gt.views])
T_est = np.stack([r.T_world_cam for r in results])
pe = metrics.pose_errors(T_est, T_gt)
mesh_al = mesh.copy()
mesh_al.apply_transform(pe.T_gt_est)
visibility = dict(depths=np.stack([v.depth for v in gt.views]), masks=np.stack([v.mask for v in gt.views]),
                  K=capture.K, T_world_cams=T_gt)
mm = metrics.mesh_metrics(mesh_al, gt.mesh, tau_mm=0.5, num_samples=METRIC_SAMPLES, visibility=visibility, seed=SEED)
ard = [float(metrics.average_relative_depth_error(r.depth, g.depth, (r.depth > 0) & g.mask)) for r, g in zip(results, gt.views)]
mae = [float(metrics.normal_mean_angular_error(r.normals, g.normals, (r.depth > 0) & g.mask)) for r, g in zip(results, gt.views)]
print(f"F-score@0.5mm {mm.fscore:.3f}  precision {mm.precision:.3f}  recall {mm.recall:.3f}  "
      f"Chamfer-L1 {mm.chamfer_l1_mm:.3f} mm")
print(f"pose error (after trajectory alignment): max {np.degrees(pe.rotation).max():.2f} deg, "
      f"{pe.translation.max() * 1e3:.2f} mm")
print(f"depth ARD (mean over views) {np.mean(ard):.4f}, normal MAE {np.mean(mae):.2f} deg")"""),
    ("md", """\
### Error map

Distance from each vertex of the reconstructed mesh to the ground-truth surface (nearest of many
points sampled on it, which adds a floor of about 0.1 mm), coloured; and the same seen from the
first camera: the reconstruction ray-cast from the ground-truth pose, next to the ground truth."""),
    ("code", """\
gt_points = metrics.sample_surface(gt.mesh, 400_000, seed=SEED)
dist_mm = cKDTree(gt_points).query(np.asarray(mesh_al.vertices), k=1)[0] * 1e3
print(f"vertex distance: median {np.median(dist_mm):.3f} mm, 90th percentile {np.percentile(dist_mm, 90):.3f} mm")

rng = np.random.default_rng(SEED)
sel = rng.choice(len(dist_mm), size=min(len(dist_mm), 30_000), replace=False)
P = np.asarray(mesh_al.vertices)[sel] * 100
fig = plt.figure(figsize=(14, 4.5), layout="constrained")
for k, azim in enumerate((-30, 30)):  # around the first camera (azimuth 0)
    ax = fig.add_subplot(1, 3, k + 1, projection="3d")
    sc = ax.scatter(P[:, 0], P[:, 1], P[:, 2], c=dist_mm[sel], s=1, cmap="inferno", vmin=0, vmax=2.0)
    ax.set_xlabel("x [cm]"), ax.set_ylabel("y [cm]"), ax.set_zlabel("z [cm]")
    ax.view_init(elev=20, azim=azim)
    ax.set_title(f"vertices coloured by error (azimuth {azim}°)")
fig.colorbar(sc, ax=fig.axes, shrink=0.6, location="left", label="distance to ground truth [mm]")
ax = fig.add_subplot(1, 3, 3)
ax.hist(dist_mm, bins=50, range=(0, max(3.0, np.percentile(dist_mm, 99))))
ax.axvline(0.5, color="k", ls="--", label="τ = 0.5 mm")
ax.set_xlabel("vertex distance to ground truth [mm]"), ax.set_ylabel("vertices"), ax.legend()
plt.show()"""),
    ("code", """\
headlight = np.array([[0.0, 0.0, -1.0]])  # a light at the camera: shading shows the shape
rec = sim.render_view(mesh_al, capture.K, capture.image_size, T_gt[0], light_directions=headlight, shadows=False)
ref = sim.render_view(gt.mesh, capture.K, capture.image_size, T_gt[0], light_directions=headlight, shadows=False)
pix = np.asarray(rec.points)[rec.mask]  # camera frame
world = pix @ T_gt[0, :3, :3].T + T_gt[0, :3, 3]
err = np.full(rec.mask.shape, np.nan)
err[rec.mask] = cKDTree(gt_points).query(world, k=1)[0] * 1e3

def shading(n, mask):
    return np.where(mask, np.clip(-n[..., 2], 0, 1), np.nan)

fig, axs = plt.subplots(1, 4, figsize=(13, 3.4))
axs[0].imshow(shading(rec.normals, rec.mask), cmap="gray")
axs[0].set_title("reconstruction")
axs[1].imshow(shading(ref.normals, ref.mask), cmap="gray")
axs[1].set_title("ground truth")
axs[2].imshow(normals_rgb(rec.normals))
axs[2].set_title("reconstruction normals")
im = axs[3].imshow(err, cmap="inferno", vmin=0, vmax=2.0)
axs[3].set_title("distance to GT [mm]")
fig.colorbar(im, ax=axs[3], fraction=0.046)
for a in axs:
    a.axis("off")
plt.show()"""),
    ("md", """\
## Next

* `jmvps reconstruct --out DIR` runs the default (36 views, shipped networks) and writes
  `mesh.ply`, `poses.json`, per-view PNGs, trajectory plots and `report.md` / `report.json`;
* `jmvps reconstruct CAPTURE --out DIR` does the same for a capture folder (`docs/capture-format.md`);
* `notebooks/differentiable_refinement.ipynb` differentiates a reconstruction loss through the
  Eq. 3 refinement."""),
]

# ----------------------------------------------------------------------------------------------
# differentiable_refinement.ipynb

REFINEMENT = [
    ("md", """\
# Differentiating through the Eq. 3 depth refinement

`jmvps.refine.refine_depth` solves the paper's Eq. 3 for one view: the log-depth that best agrees
with the normals' gradients, weighted by their confidence Λ, and with the depth prior, weighted by
1 − Λ. It is a pure JAX function whose derivatives come from the implicit-function theorem (an
adjoint linear solve), so `jax.grad` goes through it.

Here we

1. take one simulated view (ground-truth depth and normals from `jmvps.sim`), make noisy normals
   with a confidence (`refine.perturb_normals`, an imitation of an uncertainty-aware PS network)
   and a biased depth prior;
2. compute a reconstruction loss, the mean squared log-depth error of the refined depth, and its
   gradient with respect to the confidence map Λ and to the prior;
3. check one gradient entry against a central finite difference;
4. take a few optax steps on a per-pixel confidence that lower the loss, and print the loss
   before and after."""),
    ("code", """\
import os

SMALL = os.environ.get("JMVPS_NB_SMALL", "0") == "1"

OBJECT = "sculpture"  # a built-in object: "sphere", "sculpture" or "blob"
SEED = 0
IMAGE_SIZE = (48, 56) if SMALL else (160, 160)  # (H, W)
OPT_STEPS = 8 if SMALL else 50
LEARNING_RATE = 0.5  # Adam, on the logits of the confidence"""),
    ("code", """\
import jax

jax.config.update("jax_enable_x64", True)  # float64 for the finite-difference check

import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
import optax

from jmvps import refine, sim"""),
    ("md", """\
## 1. A simulated view and noisy inputs

The first stop of the default trajectory, rendered by `jmvps.sim` (ground-truth depth, normals and
mask); the refinement's inputs are noisy normals with a confidence and a biased prior."""),
    ("code", """\
H, W = IMAGE_SIZE
f = 240.0 * min(H, W) / 250.0  # the default rig's field of view at this image size
K = np.array([[f, 0.0, (W - 1) / 2.0], [0.0, f, (H - 1) / 2.0], [0.0, 0.0, 1.0]])
mesh = sim.make_object(OBJECT, seed=SEED)
T_world_cam = sim.trajectory("smooth", num_stops=1)[0]


def simulated_view(key, T_world_cam):
    \"\"\"Ground truth of one view and the refinement's noisy inputs (float64, camera frame).\"\"\"
    v = sim.render_view(mesh, K, (H, W), T_world_cam, light_directions=np.array([[0.0, 0.0, -1.0]]), shadows=False)
    depth, normals, mask = np.asarray(v.depth, np.float64), np.asarray(v.normals, np.float64), np.asarray(v.mask)
    key_normals, key_prior = jax.random.split(key)
    n_ps, lam_ps = refine.perturb_normals(key_normals, normals, mask, depth=depth)
    # A monocular prior's error is mostly low-frequency: a smooth relative bias plus a little noise.
    rng = np.random.default_rng(np.asarray(jax.random.randint(key_prior, (), 0, 2**31 - 1)).item())
    vv, uu = np.mgrid[:H, :W] / max(H, W)
    phase = rng.uniform(0, 2 * np.pi, 3)
    bias = (0.03 * np.sin(2 * np.pi * 1.5 * uu + phase[0]) + 0.02 * np.cos(2 * np.pi * 1.1 * vv + phase[1])
            + 0.015 * np.sin(2 * np.pi * 2.3 * (uu + vv) + phase[2]))
    bias -= bias[mask].mean()
    prior = np.where(mask, depth * np.exp(bias + 0.003 * rng.standard_normal((H, W))), 0.0)
    return dict(depth=depth, normals=normals, mask=mask, n_ps=np.asarray(n_ps, np.float64),
                lam_ps=np.asarray(lam_ps, np.float64), prior=prior)


train = simulated_view(jax.random.PRNGKey(SEED), T_world_cam)
print(f"{H}x{W} pixels, {train['mask'].sum()} object pixels")"""),
    ("code", """\
def angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(a * b, -1), -1.0, 1.0)))


m = train["mask"]
fig, axs = plt.subplots(1, 4, figsize=(13, 3))
panels = [
    (np.where(m, train["depth"] * 100, np.nan), "GT depth [cm]", "viridis"),
    (np.where(m, (train["prior"] / np.where(m, train["depth"], 1) - 1) * 100, np.nan), "prior error [%]", "coolwarm"),
    (np.where(m, angle_deg(train["n_ps"], train["normals"]), np.nan), "normal error [deg]", "magma"),
    (np.where(m, train["lam_ps"], np.nan), "confidence Λ", "viridis"),
]
for a, (img, title, cmap) in zip(axs, panels):
    fig.colorbar(a.imshow(img, cmap=cmap), ax=a, fraction=0.046)
    a.set_title(title)
    a.axis("off")
plt.show()"""),
    ("md", """\
## 2. The loss and its gradient

The loss is the mean squared log-depth error of the refined depth over the object's pixels,
`mean((log z_refined − log z_gt)²)`. The solver tolerances are tight (relative residual 1e-12) so
that the finite-difference check below measures the derivative, not the solver's stopping point."""),
    ("code", """\
CONFIG = refine.RefineConfig(solver=refine.SolverConfig(method="cg", tol=1e-12, max_steps=20_000,
                                                        adjoint_tol=1e-12, adjoint_max_steps=20_000))


def loss_fn(confidence, prior, view):
    \"\"\"Mean squared log-depth error of Eq. 3's refined depth against the ground truth.\"\"\"
    mask = view["mask"]
    res = refine.refine_depth(prior, view["n_ps"], confidence, mask, K, CONFIG)
    err = jnp.where(mask, res.log_depth - jnp.log(jnp.where(mask, view["depth"], 1.0)), 0.0)
    return jnp.sum(err**2) / jnp.sum(mask)


loss_and_grads = jax.jit(jax.value_and_grad(lambda lam, prior: loss_fn(lam, prior, train), argnums=(0, 1)))
loss0, (g_lam, g_prior) = loss_and_grads(train["lam_ps"], train["prior"])
g_lam, g_prior = np.asarray(g_lam), np.asarray(g_prior)
zeros = np.zeros((H, W))
print(f"loss with the prior alone (Λ = 0): {float(loss_fn(zeros, train['prior'], train)):.3e}")
print(f"loss with Eq. 3 and the PS confidence: {float(loss0):.3e}")"""),
    ("code", """\
def signed(img, mask, ax, title):
    lim = np.percentile(np.abs(img[mask]), 99)
    ax.figure.colorbar(ax.imshow(np.where(mask, img, np.nan), cmap="RdBu_r", vmin=-lim, vmax=lim), ax=ax, fraction=0.046)
    ax.set_title(title)
    ax.axis("off")


fig, axs = plt.subplots(1, 3, figsize=(11, 3.2))
signed(g_lam, m, axs[0], "∂loss / ∂Λ")
signed(g_prior * train["prior"], m, axs[1], "∂loss / ∂log z_prior")
fig.colorbar(axs[2].imshow(np.where(m, angle_deg(train["n_ps"], train["normals"]), np.nan), cmap="magma"), ax=axs[2],
             fraction=0.046)
axs[2].set_title("normal error [deg]")
axs[2].axis("off")
plt.show()"""),
    ("md", """\
## 3. Finite-difference check

Central differences in float64 at the pixels with the largest gradient entries (for Λ, among
pixels whose Λ is not at a clip bound)."""),
    ("code", """\
def central_difference(fun, x, index, eps):
    e = np.zeros_like(x)
    e[index] = eps
    return (float(fun(x + e)) - float(fun(x - e))) / (2 * eps)


FD_RTOL = 1e-5  # the suite's finite-difference tolerance (tests/tolerances.py, FD_TOL)
inner = m & (train["lam_ps"] > 0.05) & (train["lam_ps"] < 0.95)
p_lam = np.unravel_index(np.argmax(np.where(inner, np.abs(g_lam), 0.0)), m.shape)
p_prior = np.unravel_index(np.argmax(np.where(m, np.abs(g_prior), 0.0)), m.shape)
fd_lam = central_difference(lambda lam: loss_fn(lam, train["prior"], train), train["lam_ps"], p_lam, 1e-5)
fd_prior = central_difference(lambda prior: loss_fn(train["lam_ps"], prior, train), train["prior"], p_prior, 1e-7)
for name, p, g, fd in [("Λ", p_lam, g_lam[p_lam], fd_lam), ("prior", p_prior, g_prior[p_prior], fd_prior)]:
    print(f"∂loss/∂{name} at pixel {tuple(int(i) for i in p)}: autodiff {g:+.10e}, finite difference {fd:+.10e}, "
          f"relative difference {abs(g - fd) / abs(fd):.1e}")
    assert np.isclose(g, fd, rtol=FD_RTOL, atol=0), (name, g, fd)"""),
    ("md", """\
## 4. Learning a per-pixel confidence

How far is the PS confidence from what Eq. 3 would want on this view? We parametrise
Λ' = σ(θ) per pixel, start from θ = logit Λ_ps, and take a few Adam steps on the loss, through
the refinement. This fits one view against its own ground truth (an oracle, not a model that
transfers to other views); it shows that the loss is differentiable and optimisable end to end,
and where the confidence should move."""),
    ("code", """\
def logit(p):
    p = np.clip(p, 1e-4, 1 - 1e-4)
    return np.log(p) - np.log1p(-p)


def confidence_of(theta):
    return jnp.where(m, jax.nn.sigmoid(theta), 0.0)


def pixel_loss(theta):
    return loss_fn(confidence_of(theta), train["prior"], train)


optimizer = optax.adam(LEARNING_RATE)


@jax.jit
def train_step(theta, opt_state):
    loss, grad = jax.value_and_grad(pixel_loss)(theta)
    updates, opt_state = optimizer.update(grad, opt_state, theta)
    return optax.apply_updates(theta, updates), opt_state, loss


theta0 = jnp.asarray(logit(train["lam_ps"]))
theta, opt_state = theta0, optimizer.init(theta0)
history = []
for step in range(OPT_STEPS):
    theta, opt_state, loss = train_step(theta, opt_state)
    history.append(float(loss))
    print(f"step {step}: loss {float(loss):.4e} (before this update)")
loss_before, loss_after = float(pixel_loss(theta0)), float(pixel_loss(theta))
print(f"loss: {loss_before:.4e} (PS confidence) -> {loss_after:.4e} (learnt), {100 * (loss_after / loss_before - 1):+.1f} %")
assert loss_after < loss_before, ("the optimiser did not lower the loss", loss_before, loss_after)"""),
    ("code", """\
lam_learnt = np.asarray(confidence_of(theta))
res_ps = refine.refine_depth(train["prior"], train["n_ps"], train["lam_ps"], m, K, CONFIG)
res_learnt = refine.refine_depth(train["prior"], train["n_ps"], lam_learnt, m, K, CONFIG)
log_gt = np.log(np.where(m, train["depth"], 1.0))
gain = np.abs(np.asarray(res_ps.log_depth) - log_gt) - np.abs(np.asarray(res_learnt.log_depth) - log_gt)

fig, axs = plt.subplots(1, 4, figsize=(15, 3.2))
axs[0].plot(history, "o-")
axs[0].set_xlabel("step"), axs[0].set_ylabel("loss")
signed(lam_learnt - train["lam_ps"], m, axs[1], "Λ' − Λ_ps")
fig.colorbar(axs[2].imshow(np.where(m, angle_deg(train["n_ps"], train["normals"]), np.nan), cmap="magma"), ax=axs[2],
             fraction=0.046)
axs[2].set_title("normal error [deg]")
axs[2].axis("off")
signed(gain * 100, m, axs[3], "log-depth error decrease [%]")
plt.show()"""),
]


def build(cells) -> nbformat.NotebookNode:
    nb = new_notebook()
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nb.metadata["language_info"] = {"name": "python"}
    nb.cells = [new_markdown_cell(src) if kind == "md" else new_code_cell(src) for kind, src in cells]
    # stable cell ids, so that a rebuild without changes leaves the files unchanged
    for i, cell in enumerate(nb.cells):
        cell["id"] = f"cell-{i:02d}"
    nbformat.validate(nb)
    return nb


def main() -> None:
    for name, cells in (("quickstart.ipynb", QUICKSTART), ("differentiable_refinement.ipynb", REFINEMENT)):
        nbformat.write(build(cells), HERE / name)
        print(f"wrote {HERE / name}")


if __name__ == "__main__":
    main()
