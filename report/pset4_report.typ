// PSET 4 report. Built by `pset4 report` from outputs/metrics.json and outputs/figures/:
// every number below is read from this run's metrics, none is typed in.
#let m = json("/metrics.json")
#let fig(name, width: 100%, caption: none) = figure(
  image("/figures/" + name + ".png", width: width), caption: caption)
// x rounded to d decimals, trailing zeros kept (1.00, not 1).
#let num(x, d: 3) = {
  let s = str(calc.round(float(x), digits: d))
  if d > 0 {
    let parts = s.split(".")
    let decimals = if parts.len() > 1 { parts.at(1).len() } else { 0 }
    if decimals == 0 { s += "." }
    s += "0" * (d - decimals)
  }
  s
}
#let pct(x, d: 1) = str(calc.round(100 * float(x), digits: d)) + " %"
#let ratio(a, b, d: 2) = num(float(a) / float(b), d: d)
// A mean squared error (m²) to three significant figures, in powers of ten when small;
// a dash for an empty part of a set (none).
#let mse(x) = if x == none [—] else {
  let x = float(x)
  if x == 0 or x >= 0.01 [#num(x, d: 3)] else {
    let e = int(calc.floor(calc.log(x, base: 10)))
    [#num(x / calc.pow(10.0, e), d: 2) × 10#super[#str(e)]]
  }
}
// A large number rounded to an integer, with thousands separators (215,073).
#let big(x) = {
  let s = str(int(calc.round(float(x))))
  let groups = ()
  while s.len() > 3 {
    groups.insert(0, s.slice(s.len() - 3))
    s = s.slice(0, s.len() - 3)
  }
  groups.insert(0, s)
  groups.join(",")
}

#set document(title: "PSET 4: solutions")
#set page(paper: "us-letter", margin: (x: 1.8cm, y: 1.8cm), numbering: "1 / 1")
#set text(size: 10pt)
#set par(justify: true)
#set heading(numbering: none)
#show figure.caption: set text(size: 9pt)

#align(center)[
  #text(size: 18pt, weight: "bold")[PSET 4: solutions] \
  #v(2pt)
  Monocular depth by view synthesis · EKF with one and two cameras · KF with a learned detector
]

#if m.values().any(s => type(s) == dictionary and s.at("configuration", default: "") == "fast") [
  #block(fill: rgb("#fde2e2"), inset: 6pt, width: 100%)[*Fast configuration.* This report
  was built from `pset4 all --fast` (the models trained briefly, fewer Monte Carlo runs): its
  numbers are not the reference ones. Run `pset4 all` for those.]
]
#let pc2 = m.at("p2").prior_comparison
#let pc3 = m.at("p3").prior_comparison
*Data.* The course's own files, dropped into `data/`, are used unchanged. Without them the
project makes its own: for problems 2 and 3 they *are* the course's files, since
`Q2E_*.npy` and `Q3D_*.npy` are the starter's simulation under its seeds
(`np.random.seed(402)` and `np.random.seed(315)`, `np.random.multivariate_normal` drawing
$w_t$ before $v_t$; to the last bit, the stereo disparities to one ulp); problem 1 uses a real
Middlebury stereo pair; problem 4's ball images are rendered to the course's measured look
(figure 4a′ measures both with one code and shows where they still differ). Camera
frame: x right, y down, z forward (metres); pixel (u, v) = (column, row), v pointing down.
Problem 4 follows the course's ball labels instead, whose y points *up* the image
($v = 240 - 500 y \/ z$); the detector reads that sign from its training labels.

*Initial covariance.* The fly starts at rest at $p_0 = (0.5, 0, 5)$ m. The handout's text
gives $P_0 = "diag"(0.1, 0.1, 0.1)$; the course's starter code (and so its grading) uses
$P_0 = "blockdiag"(#str(pc2.sigma_0_starter) I_3, 0 I_3)$. The filters default to the
starter's value, the handout's is one argument away (`EKF(z, sigma_0=HANDOUT_INITIAL_COV)`).
The difference is small: on the data of 2e the position means differ by at most
#num(pc2.max_position_difference_m) m (RMS #num(pc2.rms_position_difference_m) m) and the
position RMSE is #num(pc2.position_rmse_starter_m) m with the starter's prior against
#num(pc2.position_rmse_handout_m) m with the handout's; on the stereo data of 3d at most
#num(pc3.max_position_difference_m) m (RMS #num(pc3.rms_position_difference_m) m), RMSE
#num(pc3.position_rmse_starter_m) against #num(pc3.position_rmse_handout_m) m. The
velocity is known to be zero either way. Ellipses and ellipsoids enclose 95 % of the
probability (radius $sqrt(chi^2_(0.95)(k))$ for dimension $k$).

= Problem 1: unsupervised monocular depth

== 1a. Stereo flip augmentation

A horizontal flip of a rectified pair mirrors the baseline: the flipped left view looks like a
right view. `StereoRandomFlip` therefore flips both images *and* swaps them (new left =
flipped old right, new right = flipped old left), with probability 0.5, so the result is again
a valid rectified pair with positive disparity.

#fig("1a_flip", caption: [1a: the Motorcycle pair after `StereoRandomFlip._flip`.])

== 1b. Other augmentations

Any transformation that keeps the two views a rectified pair, applied to both alike.
*Photometric* changes (brightness, contrast, gamma, colour shifts, noise, blur) move no pixel,
so they are always safe (Monodepth draws random gamma, brightness and colour shifts and
applies the same ones to both views); small differences between the views would also mimic
two real cameras. A
*common crop* of both views at the same window keeps corresponding points on the same row and
their pixel disparity unchanged. *Scaling* both views alike keeps the pair rectified, but it
changes the focal length in pixels, hence the depth–disparity relation $d = f b \/ z$ the
network learns, so it is best kept small (or the crop and the scale chosen so that $f$ stays
fixed). Not allowed: flipping, cropping or shifting one view alone, vertical shifts, and
rotations, which all break the same-row (epipolar) geometry of the rectified pair.

== 1c. The horizontal bilinear sampler

`bilinear_sampler(img, disp)` returns `img[..., y, x + disp·(W − 1)]`, linear in $x$ only, zeros
outside. The disparity is in the starter's 0–1 image coordinates ($x = 0$ and $x = 1$ are the
centres of the first and last pixel): its recipe, `grid_sample` on `linspace(0, 1, W) + disp`
with `align_corners=True`, which ours equals to $10^(-12)$ in double precision, without the
rounding that moves its rows. Shifting by $plus.minus 0.5$ moves the image by half of that range,
$(W - 1) \/ 2$ pixels; the half that comes from outside the image is zero (black).

#fig("1c_shift", caption: [1c: the left view sampled with a constant disparity of $+0.5$ and $-0.5$.])

== 1d. View synthesis

#let p1 = m.at("p1")
`generate_image_left(img_r, disp_l)` rebuilds the left view from the right one and
`generate_image_right(img_l, disp_r)` the right view from the left one. On the pixels with
known ground-truth disparity the rebuilt left view has a mean L1 error of
#num(p1.l1_rebuilt_left) (images in [0, 1]) against #num(p1.l1_unwarped_left) for the
unwarped right view, and the rebuilt right view #num(p1.l1_rebuilt_right) against
#num(p1.l1_unwarped_right). (The right disparity is not measured by Middlebury: it is derived from the left one by
forward warping, the nearer surface winning, so its rebuilt view is the better one by
construction.) What remains is occlusion (pixels seen by one camera only),
specular highlights, and the strip at the left edge of the left view whose source lies outside
the right image.

#fig("1d_rebuilt_views", caption: [1d: rebuilt views beside the real ones, with error maps.])
#fig("1d_rebuilt_disparities", caption: [1d: the disparities warped the same way,
  $"disp"'_l$ = `generate_image_left(disp_r, disp_l)` and $"disp"'_r$ =
  `generate_image_right(disp_l, disp_r)`.])

== 1e. Why the boundary artifacts appear

#let dp = m.at("p1_depth")
#let el = dp.edge_px.left_plain
#let ep = dp.edge_px.left_post_processed
#let er = dp.edge_px.right_plain
A scene point seen in the leftmost columns of the left image is, in the right image,
$d$ pixels further left: for $u < d$ it falls outside the right camera's field of view. So
`generate_image_left(img_r, disp_l)` can only sample the zeros outside the image there: no
disparity reconstructs those pixels, the appearance loss gives no (or a misleading) signal,
and the left-right consistency term cannot help either, because $"disp"'_l$ samples
$"disp"_r$ outside the image too. The network fills these columns only by smoothness and by
what it learned elsewhere, hence the artifacts. The mirror holds for the rightmost columns of
the right disparity: those points are not even in the input (left) image. The artifacts are
bands about as wide as the largest disparity, on the left of the left disparity and on the
right of the right disparity, as in the paper's Figure 3 (here @fig-paper-figure3).

We can show this because we train a small Monodepth network ourselves, on synthetic road
scenes where the true disparity is known (#dp.training.train_pairs training pairs of
#dp.training.image_size.at(0) × #dp.training.image_size.at(1) pixels, #dp.training.steps
steps, #calc.round(dp.training.train_seconds) s on a CPU; evaluated on
#dp.held_out_pairs held-out pairs). Its mean absolute disparity error is
#num(el.edge, d: 2) px in the left border band (#dp.edge_px.band_columns columns) of the left
disparity against #num(el.interior, d: 2) px in the interior (#num(el.ratio, d: 1) times) and
#num(el.opposite_edge, d: 2) px at the opposite border; for the right disparity
#num(er.edge, d: 2) px at its right border against #num(er.interior, d: 2) px inside. Every
image border is a little worse than the interior (less context for the network), but the
occluded border is the worst. Monodepth's post-processing, which averages the prediction with
the mirrored prediction of the mirrored image and ramps to the mirrored one at the left edge
(where the mirrored image has its good right side), lowers the left-border error to
#num(ep.edge, d: 2) px; in a second training run (another seed) it left it unchanged
(#num(dp.seed_study.at(2).left_edge_px_plain, d: 2) and
#num(dp.seed_study.at(2).left_edge_px_post_processed, d: 2) px), so on our small network the
effect is weak. Abs rel on the held-out pairs is #num(dp.plain.abs_rel) plain and
#num(dp.post_processed.abs_rel) post-processed (δ < 1.25: #pct(dp.plain.a1) and
#pct(dp.post_processed.a1)). Without the left-right consistency term the network reaches
#num(dp.no_lr.plain.abs_rel) (left-border error #num(dp.no_lr.edge_px.left_plain.edge, d: 2) px):
on these simple scenes and with the zero padding at the borders, the consistency term does
not help.

#fig("1e_figure3", caption: [The paper's Figure 3 reproduced: input, predicted and true disparities.]) <fig-paper-figure3>
#fig("1e_edge_error", caption: [1e measured: disparity error against the image column, with
  and without post-processing and the consistency term.])

#pagebreak()
= Problem 2: EKF with a monocular camera

#let p2 = m.at("p2")

== 2a. Process and noise model

With $Delta t = 0.1$ s, $x = (p, xi)$:
$ A = mat(I_3, Delta t I_3; 0, 0.8 I_3), quad
  Q = mat(0, 0; 0, 0.05 I_3), quad R = mat(5, 0; 0, 5) "px"^2 . $
The noise $w = Delta t a_t$ enters the velocity only, so $Q$ is zero on the position block.

== 2b. Observation model

$ h(x) = vec(f p_x / p_z + c_x, f p_y / p_z + c_y), quad f = 500, (c_x, c_y) = (320, 240). $

== 2c. Simulated trajectory and measurements

#fig("2c_simulation", caption: [2c: 100 steps from rest at $p_0$, and the measurements in the image.])

== 2d. Jacobian

$ H = (partial h) / (partial x) = mat(
  f / p_z, 0, -f p_x / p_z^2, 0, 0, 0;
  0, f / p_z, -f p_y / p_z^2, 0, 0, 0) . $

== 2e. The extended Kalman filter

#fig("2e_predicted_measurements", width: 80%,
  caption: [2e: predicted measurements $h(hat(x)^-_t)$ with the 95 % ellipses of
  $S_t = H P^-_t H^T + R$ over the measurements.])
#fig("2e_estimated_positions", width: 75%,
  caption: [2e: estimated positions with 95 % ellipsoids (every 10 steps) over the true trajectory.])
#fig("2e_per_axis", width: 85%, caption: [2e: each state component with its $plus.minus 2 sigma$ band.])

== 2f. Uncertainty in the different dimensions

#let d = p2.data_run
#let mc = p2.monte_carlo
The camera measures two bearing angles, not range. The lateral coordinates are pinned down
by every measurement (a pixel of noise $sqrt(5)$ px at $z approx 5$ m is about
#num(calc.sqrt(5) * 5 / 500 * 100, d: 1) cm), but depth enters $h$ only through the scale
$f\/p_z$: a single image carries almost no information about $p_z$, and the only source is the
way the image motion couples to the motion model. So the depth uncertainty is not reduced at
all: it grows from the prior ($sqrt(#str(pc2.sigma_0_starter)) = #num(calc.sqrt(pc2.sigma_0_starter), d: 2)$ m) until the process noise and that weak
information balance. On the data of 2e the mean posterior standard deviations are
x #num(d.mean_std.x) m, y #num(d.mean_std.y) m and z #num(d.mean_std.z) m,
and the RMSEs x #num(d.rmse.x) m, y #num(d.rmse.y) m, z #num(d.rmse.z) m; over
#mc.runs Monte Carlo runs the mean standard deviations are x #num(mc.mean_std.x),
y #num(mc.mean_std.y), z #num(mc.mean_std.z) m: depth is about
#ratio(mc.mean_std.z, calc.max(mc.mean_std.x, mc.mean_std.y), d: 0) times more uncertain
than the lateral position, and the ellipsoids are long needles along the line of sight. The
lateral uncertainty itself grows with depth (it scales with $p_z \/ f$) and with the depth
uncertainty (an error in $p_z$ turns into a lateral error of $(p_x\/p_z) delta p_z$), so x and y
differ as the fly's offset from the optical axis differs. The velocities are never measured:
the lateral ones are inferred from the image motion (std #num(mc.mean_std.vx, d: 2) m/s), while
the depth velocity's std, #num(mc.mean_std.vz, d: 2) m/s, is that of its stationary prior
$sqrt(0.05 \/ (1 - 0.8^2)) approx 0.37$ m/s: it is not observed at all.

#fig("2_consistency", width: 80%, caption: [Consistency over #p2.nees.runs Monte Carlo runs
  (initial states drawn from the filter's own prior $N(p_0, P_0)$): the NIS is consistent (mean
  #num(p2.nis.mean, d: 2), #pct(p2.nis.fraction_in_band, d: 0) of the steps in the 95 % band);
  the NEES (mean #num(p2.nees.mean, d: 2) for dimension 6, #pct(p2.nees.fraction_in_band, d: 0)
  of the steps in band) starts consistent and climbs above its band after a few seconds: depth is
  barely observable, and linearising about a wrong depth makes the filter overconfident.])

*Beyond the EKF.* How far off is the graded EKF, and what fixes it? The yardstick is a
Rao-Blackwellised particle filter: given the depth track $(p_z, v_z)$, the rest of the state
is linear-Gaussian (the process keeps depth apart, and $h$ is affine in $(p_x, p_y)$ once
$p_z$ is known), so particles carry only the depth and each runs an exact Kalman filter for the
rest. Its own Monte Carlo error is #pct(p2.reference_mc_fraction.x), #pct(p2.reference_mc_fraction.y)
and #pct(p2.reference_mc_fraction.z) of its MSE (x, y, z), small enough to judge the others by.
On #p2.reference_sizes.runs Monte Carlo runs drawn from the prior (the RMSE ratios on the
reference's #p2.reference_sizes.reference_runs):

#let filter-rows(section) = {
  let names = ("ekf": [EKF (graded)], "iekf": [iterated EKF], "ukf": [unscented KF],
               "inverse_depth": [inverse-depth EKF])
  names.pairs().map(((key, label)) => {
    let f = section.filters.at(key)
    let r = f.rmse_over_reference
    (label, [#num(r.x, d: 2), #num(r.y, d: 2), #num(r.z, d: 2)], pct(f.nees_fraction_in_band, d: 0),
     pct(f.nis_fraction_in_band, d: 0), num(f.us_per_step, d: 1))
  }).flatten()
}
#align(center, table(columns: 5, align: (left, right, right, right, right),
  [*mono*], [*RMSE / reference (x, y, z)*], [*NEES in band*], [*NIS in band*], [*µs / step*],
  ..filter-rows(p2),
))

#let worst(f) = calc.max(f.rmse_over_reference.x, f.rmse_over_reference.y, f.rmse_over_reference.z)
#let mono-f = p2.filters
The EKF linearises $h$ about its predicted depth and so believes the depth it has guessed: its
NEES leaves the band after a few seconds (overconfident; #pct(mono-f.ekf.nees_fraction_in_band, d: 0)
of the steps in band). The iterated EKF moves the linearisation point to the posterior *mode*,
which for this skewed depth posterior is not its mean, and the shift accumulates from step to
step: it does worst (RMSE #num(worst(mono-f.iekf), d: 1) times the reference's on its worst
axis). The unscented filter spreads sigma points along the needle but keeps one Gaussian in
Cartesian coordinates and behaves like the EKF. The inverse-depth parametrisation,
$y = (p_x\/p_z, p_y\/p_z, 1\/p_z, v\/p_z)$, makes the pinhole measurement *linear* in the
state, so the update is exact and the Gaussian lives where the bearing-only posterior is
nearly Gaussian: its NEES stays in band on #pct(mono-f.inverse_depth.nees_fraction_in_band, d: 0)
of the steps, at #ratio(mono-f.inverse_depth.us_per_step, mono-f.ekf.us_per_step, d: 1) times
the EKF's cost. Consistent is not optimal, though: its RMSE is
#num(worst(mono-f.inverse_depth), d: 2) times the reference's on its worst axis, against
#num(worst(mono-f.ekf), d: 2) for the EKF, so no filter here is both consistent and within
5 % of the reference. What remains is what one Gaussian, in either coordinate system, cannot
hold of the skewed depth posterior that the reference carries as particles.

#fig("2f_filters", width: 85%, caption: [Mono: mean NEES per step of each filter over the Monte
  Carlo runs, with the 95 % band (grey).])

#pagebreak()
= Problem 3: EKF with a stereo camera

#let p3 = m.at("p3")

== 3a. Observation model

With baseline $b = 0.2$ m and the right camera at $+b$ along x, the right image sees
$u^R = f (p_x - b) \/ p_z + c_x$, so the disparity is $d^L = u^L - u^R = f b \/ p_z > 0$ and
$ h(x) = vec(f p_x \/ p_z + c_x, f p_y \/ p_z + c_y, f b \/ p_z) . $

== 3b. Jacobian

$ H = mat(
  f / p_z, 0, -f p_x / p_z^2, 0, 0, 0;
  0, f / p_z, -f p_y / p_z^2, 0, 0, 0;
  0, 0, -f b / p_z^2, 0, 0, 0) . $

== 3c. Observation noise

$z = M (u^L, v^L, u^R, v^R)^T$ with $M = mat(1, 0, 0, 0; 0, 1, 0, 0; 1, 0, -1, 0)$ and
independent pixel noise of covariance $5 I_4$, so
$ R = 5 M M^T = mat(5, 0, 5; 0, 5, 0; 5, 0, 10) "px"^2 . $
The disparity noise has twice the pixel variance and is correlated with the noise on $u^L$
(they share it). The predictions in the right image follow from the same linear map:
$z^R = (u^L - d^L, v^L)$ with covariance $M_R S M_R^T$, $M_R = mat(1, 0, -1; 0, 1, 0)$.

== 3d. The stereo EKF

#fig("3d_predicted_measurements", caption: [3d: predicted measurements with 95 % ellipses over
  the measurements, in the left and in the right image.])
#fig("3d_estimated_positions", caption: [3d: estimated positions with 95 % ellipsoids over the
  true trajectory (3D, and seen from above).])

== 3e. $(u^L, v^L, d^L)$ or triangulated $(x, y, z)$?

#let sr = p3.stereo_rmse
#let mr = p3.mono_rmse
*For $(u^L, v^L, d^L)$.* The noise lives where it is made: pixel noise is (close to) Gaussian,
independent of the state, and $R$ is a constant matrix derived in 3c. Triangulation
$z = f b \/ d$ is a strongly nonlinear function of the measurement: its noise grows with the
square of the depth ($sigma_z = z^2 sigma_d \/ (f b)$, about
#num(calc.pow(5, 2) * calc.sqrt(10) / (500 * 0.2), d: 2) m at 5 m for $sigma_d = sqrt(10)$ px),
it is skewed and heavy-tailed (a disparity near zero sends the point to infinity, a negative
one behind the camera), and x, y, z errors are strongly correlated. A Kalman filter on
triangulated points would need a state-dependent, non-diagonal $R$ and would still treat a
skewed error as Gaussian. With $(u^L, v^L, d^L)$ a small or negative measured disparity is
just a measurement with a large residual, and the filter weighs it correctly.

*For $(x, y, z)$.* The observation becomes linear, $h(x) = [I_3 | 0] x$: a plain Kalman filter,
no Jacobian, no linearisation error, and estimates and measurements in the same units.
Triangulation also makes the measurement easy to gate or fuse with other 3D sensors.

On #p3.monte_carlo_runs Monte Carlo trajectories the stereo EKF reaches a position RMSE of
x #num(sr.x) m, y #num(sr.y) m, z #num(sr.z) m, against x #num(mr.x), y #num(mr.y),
z #num(mr.z) m for the mono EKF on the same trajectories and the same left-image noise
(ratios #num(p3.mono_over_stereo_rmse.x, d: 2), #num(p3.mono_over_stereo_rmse.y, d: 2),
#num(p3.mono_over_stereo_rmse.z, d: 2)). The stereo filter is close to consistent: NEES mean
#num(p3.stereo_nees.mean, d: 2) for dimension 6 (#pct(p3.stereo_nees.fraction_in_band, d: 0) of
the steps in the 95 % band; the excess is in the first second, linearised about the wide
prior), NIS mean #num(p3.stereo_nis.mean, d: 2) for dimension 3
(#pct(p3.stereo_nis.fraction_in_band, d: 0) in band).

#fig("3_mono_vs_stereo_std", caption: [Posterior standard deviation of x, y, z over time,
  mono against stereo, on one scale.])
#fig("3_consistency", width: 80%, caption: [Stereo EKF: NEES and NIS averaged over
  #p3.stereo_nees.runs Monte Carlo runs, with their 95 % bands.])

*How close to optimal?* A bootstrap particle filter with #big(p3.pf_particles) particles
approximates the minimum-mean-square-error estimate of this model. Its RMSE can only exceed
the optimum's, so the ratio EKF / particle filter is a lower bound on how far the EKF is from
optimal. On #p3.pf_runs of the trajectories it is #num(p3.ekf_over_pf_rmse_stereo.x, d: 2),
#num(p3.ekf_over_pf_rmse_stereo.y, d: 2) and #num(p3.ekf_over_pf_rmse_stereo.z, d: 2) for
stereo (x, y, z): the stereo EKF is at least as good as this particle filter, whose own
sampling error is still visible (its Monte Carlo variance is
#pct(p3.pf_relative_mc_variance_stereo.z, d: 0) of its MSE in z, and its effective sample size
falls to #num(p3.pf_min_effective_size_stereo, d: 1) at times); the linearisation costs the
stereo EKF little. For mono the ratios are #num(p3.ekf_over_pf_rmse_mono.x, d: 2),
#num(p3.ekf_over_pf_rmse_mono.y, d: 2) and #num(p3.ekf_over_pf_rmse_mono.z, d: 2): the mono
EKF is measurably worse than the optimum, by at least these factors; the mono posterior is a
long thin needle along the line of sight, poorly represented both by the EKF's Gaussian and by
the particle cloud (whose Monte Carlo variance reaches
#pct(p3.pf_relative_mc_variance_mono.z, d: 0) of its MSE in z), so the true gap may be larger.

#fig("3_pf_rmse", caption: [Position RMSE over time: EKF against the particle filter, mono and stereo.])

*The filters of 2f, stereo.* With the disparity, depth is measured and the posterior is
close to Gaussian; every filter comes near the Rao-Blackwellised reference (its Monte Carlo
error #pct(p3.reference_mc_fraction.z) of its MSE in z):

#align(center, table(columns: 5, align: (left, right, right, right, right),
  [*stereo*], [*RMSE / reference (x, y, z)*], [*NEES in band*], [*NIS in band*], [*µs / step*],
  ..filter-rows(p3),
))

#fig("3_filters", width: 85%, caption: [Stereo: mean NEES per step of each filter over the
  Monte Carlo runs, with the 95 % band (grey).])

#pagebreak()
= Problem 4: KF with a learned observation model

#let p4 = m.at("p4")
#let xyz(v, d: 3) = num(v.at(0), d: d) + ", " + num(v.at(1), d: d) + ", " + num(v.at(2), d: d)
#let cam = p4.camera_fit

The images are rendered by this project to match the course's own files in every measured
statistic (figure 4a′): a shaded red sphere of radius 0.2 m, darker toward its limb, on an
exactly white background, 640 × 480, no pixel noise. Training and test positions are uniform
in $x, y in [-3, 3]$ m and $z in [4, 9]$ m, as the course's, so some balls are partly or
wholly out of view (table below). The
trajectory is one run of the process model of problem 2 from $p_0$ at rest, 1000 frames;
`Q4D_data` is the same run with #p4.blank_frames frames pure white (the ball occluded), in 33
runs of 1 to 14 frames, as in the course's file. Positions are in the labels' frame: x right,
y #p4.label_y_direction, z forward.

#fig("4_render_vs_course", caption: [4a′: the test images of `data/` against the course's own
  (its 2022 test set), both measured by the same code (`ball.stats`): the clearly red radius
  against depth, the number of distinct colours per image, the radial colour profile and the
  label convention fitted to the ball's centroid. The radius and the labels agree; the colour
  count and the rim of the profile show where our shading still differs from the course's.])

== 4a. The learned detector

*The camera comes from the labels.* Nothing about the camera is built into the detector. From
the training images whose ball is wholly in view, a robust least-squares fit of the red blob's
centroid and radius against the labels gives $u = f_x x\/z + c_x$, $v = f_y y\/z + c_y$ and
radius $k\/z$: here $f_x = #num(cam.fx, d: 1)$, $c_x = #num(cam.cx, d: 1)$,
$f_y = #num(cam.fy, d: 1)$, $c_y = #num(cam.cy, d: 1)$ px and $k = #num(cam.k, d: 1)$ px·m.
The negative $f_y$ is the course's convention ($v = 240 - 500 y \/ z$); a test flips the labels'
y and the detector reaches the same error.

*Every image.* The handout's MSE is over the whole set, so the detector answers for every
image, by what the image shows:

- *a ball seen whole* (its blob touches no border): a small CNN on the image downsampled to
  160 × 120 predicts a per-pixel map of the ball; its weighted mean gives the ball's image
  position, its area the depth, and the fitted mapping the 3D point. A second head says
  whether a ball is visible at all. #p4.epochs epochs on #p4.training_images_used images on
  the #upper(p4.training_device) took #calc.round(p4.training_seconds) s;
- *a ball cut by the border*: its centre may lie outside the frame, which a keypoint inside
  the image cannot express. The visible arc fixes it: the detector fits the label position of
  the sphere whose perspective image covers exactly the image's red ink and none of the white
  around it (pixels outside the frame are not observed), starting from the outline's circle
  and from a range of depths, and averages the fits that explain the image equally well (a
  thin sliver leaves a valley of them). The sphere's radius is calibrated on the training
  images: #num(p4.locator_fit.radius, d: 4) m;
- *a white image*: nothing can be located, and under squared error the best guess is the mean
  position of the white training images, (#xyz(p4.locator_fit.white_guess, d: 2)) m. What that
  guess leaves on the white test images is a *floor* that no detector can go below. The
  detector gives that one answer for every white image, which is how the filter of 4d knows it.

Mean squared error over x, y, z (m²), over every image, with its parts (the learning curve's
training MSE is instead the average of each epoch's mini-batch losses, on balls in view):

#align(center, table(columns: 5, align: (left, right, right, right, right),
  [], [*train*], [images], [*test*], [images],
  [*every image (the handout's MSE)*], [*#mse(p4.train_mse)*], [#p4.train_images],
    [*#mse(p4.test_mse)*], [#p4.test_images],
  [ball wholly in view (CNN)], [#mse(p4.train_mse_in_view)], [#p4.train_in_view_count],
    [#mse(p4.test_mse_in_view)], [#p4.test_in_view_count],
  [ball partly in view], [#mse(p4.train_mse_partly_in_view)], [#p4.train_partly_in_view_count],
    [#mse(p4.test_mse_partly_in_view)], [#p4.test_partly_in_view_count],
  [#h(1em) of which ≥ ¼ of the disc in view], [#mse(p4.train_mse_partly_in_view_quarter)],
    [#p4.train_partly_in_view_quarter_count], [#mse(p4.test_mse_partly_in_view_quarter)],
    [#p4.test_partly_in_view_quarter_count],
  [not in view (white image)], [#mse(p4.train_mse_not_in_view)], [#p4.train_not_in_view_count],
    [#mse(p4.test_mse_not_in_view)], [#p4.test_not_in_view_count],
  [floor forced by the white images], [#mse(p4.train_mse_floor)], [],
    [#mse(p4.test_mse_floor)], [],
  [classical baseline, in view], [], [], [#mse(p4.baseline_test_mse)], [#p4.R_images],
))

A white image has an irreducible error: it holds no information about where the ball is, so
every detector must answer it with one fixed guess, and the mean white training position is
the guess with the least expected squared error. Of the test MSE, #mse(p4.test_mse_floor) m²
is that floor; the rest, #mse(p4.test_mse - p4.test_mse_floor) m², is what the detector
adds on the images that show a ball.

The test RMSE per axis on the balls in view is #xyz(p4.detector_test_rmse_xyz) m (x, y, z):
depth is the hard axis. The visibility head is right on
#pct(p4.test_visibility_accuracy, d: 0) of the test images. The baseline (red-pixel
segmentation, centroid and apparent radius, back-projected through the same fitted
mapping) reaches #xyz(p4.baseline_test_rmse_xyz) m on the balls in view, #if p4.baseline_test_mse > p4.test_mse_in_view [an MSE
#ratio(p4.baseline_test_mse, p4.test_mse_in_view, d: 1) times the CNN's.] else [the CNN's MSE being
#ratio(p4.test_mse_in_view, p4.baseline_test_mse, d: 1) times the baseline's.] In the image both find the
ball to a fraction of a pixel (RMS error in u, v: CNN
#num(p4.detector_test_pixel_rmse_uv.at(0), d: 2), #num(p4.detector_test_pixel_rmse_uv.at(1), d: 2)
px; baseline #num(p4.baseline_test_pixel_rmse_uv.at(0), d: 2),
#num(p4.baseline_test_pixel_rmse_uv.at(1), d: 2) px), so most of the lateral error is the depth
error seen along the ray, $x = (u - c_x) z \/ f_x$.

#fig("4a_learning_curve", width: 65%, caption: [4a: training and test MSE per epoch (balls in view).])
#fig("4a_test_examples", width: 90%, caption: [4a: test images, whole, cut by the border and white,
  with the true (+) and the estimated (×) centre; a dashed line is the image border.])
#fig("4a_partly_visible", width: 65%, caption: [4a: balls cut by the image border: squared
  error of the silhouette fit against the visible fraction of the ball's disc.])

== 4b. Kalman filter on the detections

The measurement model is linear, $z = [I_3 | 0] x + v$, so the filter is the ordinary Kalman
filter (the shared loop of problems 2 and 3 with a constant $H$). Every number of 4b–4d comes
from the course's own call, `Q4_solution().KF(z[1:], mu_0, sigma_0, remove_outliers)`, with
its prior ($mu_0$ the first ground-truth position at rest, $sigma_0 = "blockdiag"(0.01 I_3, 0)$)
on the predictions file alone; the unpacked autograder archive gives the same to $10^(-9)$.
$R$ is not guessed, and it belongs to the detections it filters: #if p4.R_kind == "noise file" [it
is the diagonal of our detector's mean squared residuals on the test images whose ball is in
view, stored by `pset4 train` with the sha256 of the predictions it wrote] else if (
p4.R_kind == "refitted") [these predictions are not our detector's, so it is the diagonal of
their mean squared residuals on `Q4B_data` against its ground truth] else [no detector has
stored one and there is nothing to fit it on: it is the default], so
$R = "diag"(#xyz(p4.R_diagonal_m2, d: 5))$ m². (A predictions file of another detector, such
as the course's own, gets $R$ and the gate refitted from its `Q4B` residuals against the
ground truth, and the graded class says so.) On `Q4B_data` the raw detections have an RMSE of
#num(p4.B_detection_rmse) m (3D) and the filtered estimate #num(p4.B_filtered_rmse) m
(#num(p4.B_filtered_to_detection_ratio, d: 2) times). The filter's predicted standard
deviation is #xyz(p4.B_predicted_std_xyz) m against an actual error of
#xyz(p4.B_filtered_rmse_xyz) m: ratios
#xyz(p4.B_actual_to_predicted_std_ratio_xyz, d: 2) (x, y, z), where above 1 the filter is
optimistic and below 1 cautious. The reason is $R$: estimated on the
#p4.gate_calibration.images test images, which cover the whole volume, it is not the size of
the errors on this sequence, which visits only part of it (raw RMSE
#xyz(p4.B_detection_rmse_xyz) m against $sqrt("diag" R)$ =
#xyz(p4.R_diagonal_m2.map(calc.sqrt)) m), and a constant $R$, as the problem asks, cannot
follow errors that vary over the volume. And the errors are
#let white = p4.B_detection_error_autocorrelation.lag_1.all(r => calc.abs(r) < 0.2)
#if white [nearly white] else [correlated] in time (lag-1 autocorrelation
#xyz(p4.B_detection_error_autocorrelation.lag_1, d: 2)), while a Kalman filter assumes
white measurement noise.

#fig("4b_trajectory", caption: [4b: estimated trajectory with the detections and the ground truth.])

== 4c. Without outlier rejection

On a blank frame the detector has nothing to see: it returns its best guess for an image
without a ball, the mean position of the white training images
(#xyz(p4.locator_fit.white_guess, d: 2) m), the same row for every blank frame. Part c uses it
as any other detection. Used as a measurement with the small $R$ tuned for real detections,
each blank frame pulls the estimate most of the way to that fixed point (the gain is large,
since $R$ is small) and corrupts the velocity; the estimate needs several frames to come back,
and a run of blank frames holds it there. The raw detections of `Q4D_data` have an RMSE of
#num(p4.D_detection_rmse_all, d: 2) m over all frames against
#num(p4.D_detection_rmse_visible) m over the visible ones, and the filtered RMSE is
#num(p4.D_no_rejection_filtered_rmse, d: 2) m instead of #num(p4.B_filtered_rmse) m.

#fig("4c_no_rejection", caption: [4c: filter on `Q4D_data` without rejection: 3D, x–z and y–z views.])

== 4d. Outlier rejection

Two tests, both inside `KF(..., remove_outliers=True)`, so that the course's call on the
predictions file alone rejects the outliers. First, *a detection that occurs three times or
more, exactly,* becomes a missing measurement (a row of NaN): the step only predicts. A
deterministic detector gives one output for one input, and a blank frame is always the same white
image, so every blank frame gets the same row, here and in the course's own predictions
files. A real ball shows the same image at most twice: the process moves the position only
through the velocity, so a ball at rest at $t = 0$ is at the same place at $t = 1$ (the
course's `Q4B` predictions repeat there), and from then on its random accelerations move it, so
no two real detections agree to the last bit. Second, the filter predicts where the next detection should be and how uncertain it is,
$hat(z) = H hat(x)^-$ with covariance $S = H P^- H^T + R$ (the handout's hint), and a detection
is rejected when its normalised innovation squared $r^T S^(-1) r$, $r = z - hat(z)$, exceeds a
gate. The gate is calibrated like $R$, on the detector's errors on the
#p4.gate_calibration.images test images of `Q4A_data` (held out from its training and from the
sequences): their largest normalised error $r^T R^(-1) r$ is
#num(p4.gate_calibration.max_normalized_error, d: 1), where Gaussian errors of covariance $R$
would reach about #num(p4.gate_calibration.gaussian_largest, d: 1). The gate is
#if p4.gate_threshold_nis > p4.gate_chi2_floor [#num(p4.gate_calibration.margin, d: 0) times
that largest error] else [the chi-square level $chi^2_3(1 - 10^(-6)) =
#num(p4.gate_chi2_floor, d: 1)$, which is larger than #num(p4.gate_calibration.margin, d: 0)
times the largest error]: an NIS of #num(p4.gate_threshold_nis, d: 0). On the clean sequence
the largest NIS is #num(p4.B_max_nis, d: 1) (#p4.B_frames_failing_gate frames above the gate);
on `Q4D_data` the visible frames reach #num(p4.D_max_visible_nis, d: 1), while the blank frames'
guesses start at #num(p4.D_min_blank_nis, d: 1)#if p4.D_min_blank_nis > p4.gate_threshold_nis [,
so the two are far apart.] else [: the guess is a plausible position, inside the gate whenever
the ball passes near it, and as a blank run goes on the predicted covariance grows until the
guess passes. The gate alone reaches a precision of #num(p4.D_gate_only_precision) and a recall
of #num(p4.D_gate_only_recall) (RMSE #num(p4.D_gate_only_filtered_rmse) m); what tells a blank
frame is that its detection repeats. The gate remains for wrong detections of frames that show a
ball.]

Of the #p4.rejected_frames frames not used, #p4.D_frames_repeated had a repeated detection and
#p4.D_frames_over_gate failed the gate; against the known blank frames (read from the images,
#p4.blank_frames of them) the precision is #num(p4.rejection_precision) and the recall
#num(p4.rejection_recall) (the repeated-detection rule alone: #num(p4.D_repeated_only_precision)
and #num(p4.D_repeated_only_recall)). The
filtered RMSE with rejection is #num(p4.D_with_rejection_filtered_rmse) m: on the visible
frames #num(p4.D_with_rejection_rmse_visible_frames) m, as on the clean sequence
(#num(p4.B_filtered_rmse) m), and on the blank frames #num(p4.D_with_rejection_rmse_blank_frames)
m, where the filter only predicts (its own predicted standard deviation there is
#num(p4.D_with_rejection_predicted_std_blank_frames) m). Runs of up to 14 blank frames
(1.4 s) are the limit of any detector: the same filter fed the *exact* positions on the
visible frames reaches #num(p4.D_bound_exact_detections_rmse) m, and ours is
#num(p4.D_with_rejection_to_bound_ratio, d: 2) times that bound.

#fig("4d_with_rejection", caption: [4d: the same with `remove_outliers=True`: the estimate on the
  frames whose detection repeats (no ball seen: the filter only predicts) is marked.])

The code: the graded filter call with its two tests (`p4.py`), the repeated-detection rule and
the gate's calibration (`common/observation_noise.py`), and the update of the shared loop
(`common/kalman.py`):

#text(size: 7.5pt, raw(sys.inputs.at("outlier_code", default: "(built by pset4 report)"), lang: "python", block: true))
