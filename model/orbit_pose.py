"""Relative pose of object-centric views as classification over orbit angles (the pose-free cameras).

The generator's cameras (and the captures polysense targets) orbit the object: each looks at the object's
centre from azimuth ``az``, elevation ``el`` and radius ``r`` with zero roll, world +Z up
(``core/frames.orbit_eye_world``). The relative pose of view ``i`` to the reference view 0 is then fixed by
three numbers per view, two of them readable from one image:

* ``el`` and ``r`` per view (:class:`OrbitPoseNet` single-view head): how much of the top is seen, how large
  the object appears; elevation is classified over bins, the log radius regressed;
* ``az_i - az_0`` per view pair (pair head): a **local correlation volume** (a cost volume over displacements,
  as optical-flow networks build) between the features of view ``i`` and those of view 0, and of view 0
  mirrored left-right (what the far side of a shape looks like), plus both views' features at the same
  pixels, feeds a small convolutional classifier over azimuth bins. Explicit matching gives a small network
  the correspondence signal that global attention from scratch did not learn (docs/model_training.md), and a
  classifier over bins cannot collapse to one mean pose the way a regressed camera token did: an ambiguous
  pair spreads its probability instead.

At inference every ordered pair is read (:meth:`OrbitPoseNet.all_pair_logits`, mirror-averaged) and the
azimuths are chosen jointly (:func:`synchronize`). Measured in docs/notes/0018-orbit-pose-network.md.

Reading order: :class:`OrbitPoseConfig`, :class:`OrbitPoseNet` (encoder, single-view head, pair head),
:func:`decode` (bins to angles), :func:`synchronize` / :func:`decode_synchronized` (every pair's reading),
:func:`cam0_from_cam_from_orbit` (angles to OpenCV ``cam0_from_cam``).
"""

from __future__ import annotations

import dataclasses
import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from polysense.model.network import background_difference


@dataclasses.dataclass(frozen=True)
class OrbitPoseConfig:
    """Architecture and angle bins of :class:`OrbitPoseNet` (saved as JSON beside its weights)."""

    image_size: int = 64
    """Square input side in pixels."""
    channels: tuple[int, ...] = (32, 64)
    """Encoder widths at 1/2 and 1/4 resolution (a stride-2 stem; the correlation runs at the last)."""
    head_channels: int = 128
    """Width of the single-view and pair convolutional heads."""
    hidden: int = 256
    """Width of the heads' MLPs."""
    azimuth_bins: int = 36
    """Bins over the relative azimuth's full circle (10 degrees each by default)."""
    elevation_min_deg: float = -20.0
    elevation_max_deg: float = 50.0
    """Range of the elevation bins (the generator samples -10..40 degrees)."""
    elevation_bins: int = 14
    correlation_radius: tuple[int, int] = (1, 4)
    """Vertical and horizontal reach of the local correlation's displacements, in feature pixels (4 image
    pixels each): an azimuth change moves a surface point sideways, an elevation change a little up or down."""
    correlation_channels: int = 32
    """Features are projected (1x1 convolution) to this width and unit-normalized before correlating."""
    radius_prior: float = 1.85
    """exp(radius head) multiplies this (the generator's mean camera radius, object units)."""
    elevation_delta_bins: int = 0
    """Bins of the pair head's elevation difference ``el_j - el_i`` over +-``elevation_delta_max_deg`` (0: no such
    head). One image fixes its elevation to ~11 deg RMS, independently per view, and that alone keeps RRA@15
    near 0.7 with exact azimuths; the pair's correspondences see the difference (:func:`combine_elevations`)."""
    elevation_delta_max_deg: float = 50.0

    def __post_init__(self) -> None:
        if self.image_size % (1 << (len(self.channels) + 2)):
            raise ValueError(f"OrbitPoseConfig: image_size {self.image_size} not divisible by the encoder's stride")
        if self.azimuth_bins < 4 or self.elevation_bins < 2:
            raise ValueError("OrbitPoseConfig: need at least 4 azimuth and 2 elevation bins")

    @property
    def azimuth_centres_rad(self) -> Tensor:
        return torch.arange(self.azimuth_bins, dtype=torch.float32) * (2 * math.pi / self.azimuth_bins)

    @property
    def elevation_delta_centres_rad(self) -> Tensor:
        step = 2 * self.elevation_delta_max_deg / max(self.elevation_delta_bins, 1)
        deg = -self.elevation_delta_max_deg + step * (
            torch.arange(self.elevation_delta_bins, dtype=torch.float32) + 0.5
        )
        return torch.deg2rad(deg)

    @property
    def elevation_centres_rad(self) -> Tensor:
        step = (self.elevation_max_deg - self.elevation_min_deg) / self.elevation_bins
        deg = self.elevation_min_deg + step * (torch.arange(self.elevation_bins, dtype=torch.float32) + 0.5)
        return torch.deg2rad(deg)


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), nn.GroupNorm(8, cout), nn.GELU())


@dataclasses.dataclass
class OrbitPoseOutput:
    """Logits of one batch: ``elevation_logits`` [B, V, E], ``log_radius`` [B, V] (log of r / radius_prior),
    ``azimuth_logits`` [B, V, A] (relative to view 0; row 0 is meaningless and set to zeros),
    ``elevation_delta_logits`` [B, V, D] (``el_v - el_0``, laid out as the azimuths; None without that head)."""

    elevation_logits: Tensor
    log_radius: Tensor
    azimuth_logits: Tensor
    elevation_delta_logits: Tensor | None = None


class OrbitPoseNet(nn.Module):
    """Orbit angles of every view of one object: elevation and radius per view, azimuth relative to view 0."""

    def __init__(self, cfg: OrbitPoseConfig = OrbitPoseConfig()):
        super().__init__()
        self.cfg = cfg
        ch = cfg.channels
        layers = [_conv(4, ch[0], 2), _conv(ch[0], ch[0])]
        for a, b in zip(ch[:-1], ch[1:]):
            layers += [_conv(a, b, 2), _conv(b, b)]
        self.encoder = nn.Sequential(*layers)
        s = cfg.image_size >> len(ch)  # feature side (16 at 64 px)
        self.feature_side = s
        h, hid = cfg.head_channels, cfg.hidden
        flat = h * (s // 4) ** 2

        # single view: elevation bins and log radius from the layout of one view's features
        self.view_head = nn.Sequential(
            _conv(ch[-1], h, 2), _conv(h, h, 2), nn.Flatten(), nn.Linear(flat, hid), nn.GELU()
        )
        self.elevation = nn.Linear(hid, cfg.elevation_bins)
        self.radius = nn.Linear(hid, 1)
        nn.init.zeros_(self.radius.weight)
        nn.init.zeros_(self.radius.bias)

        # view pair: local correlation with view 0 and with view 0 mirrored, plus both views' features
        ry, rx = cfg.correlation_radius
        corr = 2 * (2 * ry + 1) * (2 * rx + 1)
        self.correlation_proj = nn.Conv2d(ch[-1], cfg.correlation_channels, 1)
        self.pair_head = nn.Sequential(
            nn.Conv2d(corr + 2 * ch[-1], h, 1), nn.GELU(), _conv(h, h, 2), _conv(h, h, 2), nn.Flatten(),
            nn.Linear(flat, hid), nn.GELU(),
        )  # fmt: skip
        self.azimuth = nn.Sequential(nn.Linear(3 * hid, hid), nn.GELU(), nn.Linear(hid, cfg.azimuth_bins))
        d = cfg.elevation_delta_bins
        self.elevation_delta = (
            nn.Sequential(nn.Linear(3 * hid, hid), nn.GELU(), nn.Linear(hid, d)) if d else None
        )  # fmt: skip

    def encode(self, rgb: Tensor) -> Tensor:
        """[N, 3, S, S] in [0, 1] -> features [N, C, S/4, S/4] (with the background-difference cue)."""
        x = torch.cat([rgb, background_difference(rgb)], 1)
        return self.encoder(x)

    def forward(self, rgb: Tensor) -> OrbitPoseOutput:
        """rgb [B, V, 3, S, S] in [0, 1]; view 0 is the reference."""
        b, v = rgb.shape[:2]
        feats = self.encode(torch.cat([rgb.flatten(0, 1), rgb[:, 0].flip(-1)], 0))
        f = feats[: b * v].unflatten(0, (b, v))  # [B, V, C, s, s]
        g = self.view_head(f.flatten(0, 1))  # [B*V, hid]
        elevation_logits = self.elevation(g).view(b, v, -1)
        log_radius = self.radius(g).view(b, v)
        g = g.view(b, v, -1)
        if v == 1:
            return OrbitPoseOutput(elevation_logits, log_radius, rgb.new_zeros(b, 1, self.cfg.azimuth_bins))

        unit = F.normalize(self.correlation_proj(feats), dim=1)
        u = unit[: b * v].unflatten(0, (b, v))
        u_ref_m = unit[b * v :]  # [B, c, s, s]: view 0 mirrored

        def refs(x: Tensor) -> Tensor:  # the reference's [B, ...] for each of the V-1 other views
            return x[:, None].expand(-1, v - 1, *x.shape[1:]).flatten(0, 1)

        az, de = self.pair_logits(
            refs(f[:, 0]), refs(u[:, 0]), refs(u_ref_m), refs(g[:, 0]),
            f[:, 1:].flatten(0, 1), u[:, 1:].flatten(0, 1), g[:, 1:].flatten(0, 1),
        )  # fmt: skip
        az = az.view(b, v - 1, -1)
        azimuth_logits = torch.cat([az.new_zeros(b, 1, az.shape[-1]), az], 1)
        if de is not None:
            de = de.view(b, v - 1, -1)
            de = torch.cat([de.new_zeros(b, 1, de.shape[-1]), de], 1)
        return OrbitPoseOutput(elevation_logits, log_radius, azimuth_logits, de)

    def pair_logits(
        self, f_ref: Tensor, u_ref: Tensor, u_ref_m: Tensor, g_ref: Tensor, f: Tensor, u: Tensor, g: Tensor
    ) -> tuple[Tensor, Tensor | None]:
        """Azimuth logits [N, A] and elevation-difference logits [N, D] (None without that head) of N views
        (features f, correlation features u, view-head vectors g) relative to N reference views (the same, and
        u_ref_m of the reference mirrored)."""
        r = self.cfg.correlation_radius
        corr = torch.cat([local_correlation(u, u_ref, r), local_correlation(u, u_ref_m, r)], 1)
        p = self.pair_head(torch.cat([corr, f, f_ref], 1))  # input: 2 x displacements + 2C channels
        h = torch.cat([p, g_ref, g], -1)
        return self.azimuth(h), (self.elevation_delta(h) if self.elevation_delta is not None else None)

    def all_pair_logits(self, rgb: Tensor, mirror_average: bool = True) -> OrbitPoseOutput:
        """One object's views rgb [1, V, 3, S, S]: as :meth:`forward`, but ``azimuth_logits`` [V, V, A] holds the
        azimuth of view j relative to view i at [i, j] for every ordered pair (the diagonal is zeros), and
        ``elevation_delta_logits`` [V, V, D] likewise (``el_j - el_i``).

        ``mirror_average``: also read the whole set mirrored left-right (every azimuth difference negates; the
        encoder has those features already, for the mirror correlation) and average the two readings' log
        probabilities (azimuth, elevation) and log radii."""
        v = rgb.shape[1]
        x = rgb[0]
        feats = self.encode(torch.cat([x, x.flip(-1)], 0))
        unit = F.normalize(self.correlation_proj(feats), dim=1)
        g_all = self.view_head(feats)
        i, j = torch.meshgrid(torch.arange(v), torch.arange(v), indexing="ij")
        off = (i != j).flatten()
        i, j = i.flatten()[off], j.flatten()[off]

        nd = self.cfg.elevation_delta_bins

        def read(f: Tensor, u: Tensor, u_m: Tensor, g: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
            logits = torch.zeros(v * v, self.cfg.azimuth_bins, dtype=feats.dtype, device=feats.device)
            de = torch.zeros(v * v, nd, dtype=feats.dtype, device=feats.device) if nd else None
            if v > 1:
                logits[off], de_off = self.pair_logits(f[i], u[i], u_m[i], g[i], f[j], u[j], g[j])
                if de is not None:
                    de[off] = de_off
            return (
                self.elevation(g),
                self.radius(g).view(v),
                logits.view(v, v, -1),
                (de.view(v, v, -1) if de is not None else None),
            )

        el, rad, az, de = read(feats[:v], unit[:v], unit[v:], g_all[:v])
        if mirror_average:  # a mirror negates every azimuth difference and keeps every elevation
            el_m, rad_m, az_m, de_m = read(feats[v:], unit[v:], unit[:v], g_all[v:])
            rev = torch.remainder(-torch.arange(self.cfg.azimuth_bins, device=az.device), self.cfg.azimuth_bins)
            not_diag = (~torch.eye(v, dtype=torch.bool, device=az.device))[..., None]
            el = 0.5 * (el.log_softmax(-1) + el_m.log_softmax(-1))
            az = 0.5 * (az.log_softmax(-1) + az_m.log_softmax(-1)[..., rev]) * not_diag  # the diagonal stays zeros
            if de is not None:
                de = 0.5 * (de.log_softmax(-1) + de_m.log_softmax(-1)) * not_diag
            rad = 0.5 * (rad + rad_m)
        return OrbitPoseOutput(el[None], rad[None], az, de)


def local_correlation(a: Tensor, b: Tensor, radius: tuple[int, int]) -> Tensor:
    """[N, (2ry+1)(2rx+1), H, W]: at every pixel of ``a``, the dot product of its feature with ``b``'s feature at
    each displacement (dy, dx), |dy| <= ry, |dx| <= rx (zero beyond the border), dy-major; a, b [N, C, H, W].

    Per vertical displacement one batched matrix product of every row of ``a`` with the padded row of ``b``
    ([W, C] x [C, W + 2rx]), of which the band |dx| <= rx is kept: more arithmetic than the shift-and-multiply
    twin (:func:`local_correlation_reference`) but in matrix products, measured 6.3x faster forward and backward
    at 32 x 32 x 32 with a (2, 8) reach on one thread (docs/probes/local_correlation_speed.py)."""
    ry, rx = radius
    n, _, h, w = a.shape
    bp = F.pad(b, (rx, rx, ry, ry)).permute(0, 2, 3, 1)  # [N, H + 2ry, W + 2rx, C]
    at = a.permute(0, 2, 3, 1)  # [N, H, W, C]
    band = (torch.arange(w, device=a.device)[:, None] + torch.arange(2 * rx + 1, device=a.device)[None]).expand(
        n, h, w, -1
    )
    rows = [(at @ bp[:, dy : dy + h].transpose(-1, -2)).gather(-1, band) for dy in range(2 * ry + 1)]
    return torch.cat(rows, -1).permute(0, 3, 1, 2)


def local_correlation_reference(a: Tensor, b: Tensor, radius: tuple[int, int]) -> Tensor:
    """Slow twin of :func:`local_correlation`: one shifted elementwise product per displacement."""
    ry, rx = radius
    h, w = a.shape[-2:]
    bp = F.pad(b, (rx, rx, ry, ry))
    shifts = [(dy, dx) for dy in range(2 * ry + 1) for dx in range(2 * rx + 1)]
    return torch.stack([(a * bp[..., dy : dy + h, dx : dx + w]).sum(1) for dy, dx in shifts], 1)


# --- bins <-> angles ----------------------------------------------------------------------------------


def circular_soft_labels(angle_rad: Tensor, centres_rad: Tensor, sigma_rad: float) -> Tensor:
    """[..., A] Gaussian soft labels of angles over circular bins (wrapped differences), rows summing to 1."""
    d = torch.remainder(angle_rad[..., None] - centres_rad + math.pi, 2 * math.pi) - math.pi
    w = torch.exp(-0.5 * (d / sigma_rad) ** 2)
    return w / w.sum(-1, keepdim=True)


def linear_soft_labels(value: Tensor, centres: Tensor, sigma: float) -> Tensor:
    """[..., E] Gaussian soft labels over ordered bins (values beyond the ends fall on the end bins)."""
    w = torch.exp(-0.5 * ((value[..., None] - centres) / sigma) ** 2) + 1e-12
    return w / w.sum(-1, keepdim=True)


def circular_mode(prob: Tensor, centres_rad: Tensor, half_window: int = 1) -> Tensor:
    """The angle [...] of the most probable bin, refined by the circular mean of it and its neighbours."""
    a = prob.shape[-1]
    top = prob.argmax(-1)
    offs = torch.arange(-half_window, half_window + 1, device=prob.device)
    idx = torch.remainder(top[..., None] + offs, a)
    w = prob.gather(-1, idx)
    ang = centres_rad.to(prob.device)[idx]
    return torch.atan2((w * ang.sin()).sum(-1), (w * ang.cos()).sum(-1))


def window_confidence(prob: Tensor, half_window: int = 1) -> Tensor:
    """Probability mass [...] within ``half_window`` bins of the most probable bin (circular)."""
    a = prob.shape[-1]
    top = prob.argmax(-1)
    offs = torch.arange(-half_window, half_window + 1, device=prob.device)
    return prob.gather(-1, torch.remainder(top[..., None] + offs, a)).sum(-1)


@dataclasses.dataclass
class OrbitAngles:
    """Decoded angles [B, V]: azimuth relative to view 0 (rad, view 0 = 0), elevation (rad), radius (object
    units), and the azimuth's confidence (mass within one bin of its mode; 1 for view 0)."""

    azimuth_rad: Tensor
    elevation_rad: Tensor
    radius: Tensor
    azimuth_confidence: Tensor


def _moments(logits: Tensor, centres: Tensor) -> tuple[Tensor, Tensor]:
    """Mean and variance [...] of the distribution over ordered bins (a bin's width^2 / 12 added)."""
    p = logits.double().softmax(-1)
    c = centres.double().to(p.device)
    mean = (p * c).sum(-1)
    var = (p * (c - mean[..., None]) ** 2).sum(-1) + (c[1] - c[0]) ** 2 / 12
    return mean, var


def combine_elevations(
    elevation_logits: Tensor, delta_logits: Tensor, cfg: OrbitPoseConfig, pairs: Tensor | None = None
) -> Tensor:
    """Elevations [V] (rad) of one object's views from each view's own reading and the pair readings of
    their differences: the least-squares solution of e_v ~ mean_v (weight 1 / var_v) and e_j - e_i ~ d_ij
    (weight 1 / var_ij) for the ordered pairs ``pairs`` [V, V] bool (default: all off the diagonal), each
    distribution summarized by its mean and variance (:func:`combine_elevations_reference` is the twin).

    elevation_logits [V, E]; delta_logits [V, V, D] (``el_j - el_i`` at [i, j])."""
    v = elevation_logits.shape[0]
    mu, var = _moments(elevation_logits, cfg.elevation_centres_rad)
    d, dvar = _moments(delta_logits, cfg.elevation_delta_centres_rad)
    if pairs is None:
        pairs = ~torch.eye(v, dtype=torch.bool, device=mu.device)
    w = torch.where(pairs, 1.0 / dvar, torch.zeros_like(dvar))  # [V, V], (i, j): e_j - e_i ~ d_ij
    lap = torch.diag(w.sum(0) + w.sum(1)) - w - w.T
    a = torch.diag(1.0 / var) + lap
    b = mu / var + (w * d).sum(0) - (w * d).sum(1)
    return torch.linalg.solve(a, b).to(elevation_logits.dtype)


def combine_elevations_reference(
    elevation_logits: Tensor, delta_logits: Tensor, cfg: OrbitPoseConfig, pairs: Tensor | None = None
) -> Tensor:
    """Slow twin of :func:`combine_elevations`: one weighted residual row per reading, solved by numpy lstsq."""
    import numpy as np

    v = elevation_logits.shape[0]
    mu, var = _moments(elevation_logits, cfg.elevation_centres_rad)
    d, dvar = _moments(delta_logits, cfg.elevation_delta_centres_rad)
    rows, rhs = [], []
    for k in range(v):
        r = np.zeros(v)
        r[k] = 1.0 / math.sqrt(float(var[k]))
        rows.append(r)
        rhs.append(float(mu[k]) / math.sqrt(float(var[k])))
    for i in range(v):
        for j in range(v):
            if i == j or (pairs is not None and not bool(pairs[i, j])):
                continue
            r = np.zeros(v)
            s = 1.0 / math.sqrt(float(dvar[i, j]))
            r[j], r[i] = s, -s
            rows.append(r)
            rhs.append(float(d[i, j]) * s)
    sol = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0]
    return torch.from_numpy(sol).to(elevation_logits.dtype)


def decode(out: OrbitPoseOutput, cfg: OrbitPoseConfig) -> OrbitAngles:
    """Logits -> angles: the refined mode of each distribution, the radius from its regression; with an
    elevation-difference head, the elevations of each object's views combined with their pair readings with
    view 0 (:func:`combine_elevations`)."""
    el_prob = out.elevation_logits.softmax(-1)
    el_c = cfg.elevation_centres_rad.to(el_prob.device)
    top = el_prob.argmax(-1, keepdim=True)
    idx = torch.cat([(top - 1).clamp(min=0), top, (top + 1).clamp(max=cfg.elevation_bins - 1)], -1)
    w = el_prob.gather(-1, idx)
    elevation = (w * el_c[idx]).sum(-1) / w.sum(-1)
    if out.elevation_delta_logits is not None and elevation.shape[1] > 1:
        v = elevation.shape[1]
        star = torch.zeros(v, v, dtype=torch.bool, device=elevation.device)
        star[0, 1:] = True
        elevation = torch.stack(
            [
                combine_elevations(el, de[None].expand(v, -1, -1), cfg, star)
                for el, de in zip(out.elevation_logits, out.elevation_delta_logits)
            ]
        )
    az_prob = out.azimuth_logits.softmax(-1)
    azimuth = circular_mode(az_prob, cfg.azimuth_centres_rad)
    conf = window_confidence(az_prob)
    azimuth[:, 0] = 0.0
    conf[:, 0] = 1.0
    return OrbitAngles(azimuth, elevation, cfg.radius_prior * out.log_radius.exp(), conf)


# --- synchronizing every pair's reading ----------------------------------------------------------------


def _view_scores(logp: Tensor, a: Tensor, k: int) -> Tensor:
    """[A] summed log-probabilities of every bin for view k's azimuth, the others held at ``a``."""
    v, _, n = logp.shape
    b = torch.arange(n, device=logp.device)
    into_k = logp[:, k].gather(1, torch.remainder(b[None] - a[:, None], n))  # [V, A]: view i's reading of k
    from_k = logp[k].gather(1, torch.remainder(a[:, None] - b[None], n))  # [V, A]: k's reading of view i
    others = torch.arange(v, device=logp.device) != k
    return (into_k + from_k)[others].sum(0)


def _total(logp: Tensor, a: Tensor) -> Tensor:
    v, _, n = logp.shape
    i, j = torch.meshgrid(torch.arange(v), torch.arange(v), indexing="ij")
    off = i != j
    return logp[i[off], j[off], torch.remainder(a[j[off]] - a[i[off]], n)].sum()


def synchronize(logp: Tensor, sweeps: int = 10) -> tuple[Tensor, Tensor]:
    """Azimuth bins [V] (view 0 at bin 0) that maximize the summed pair log-probabilities ``logp`` [V, V, A]
    (``logp[i, j, k]``: view j is k bins from view i), and each view's conditional distribution [V, A] over its
    bin given the others (view 0: a one-hot). Coordinate ascent from every view's own direct readings (V
    starts); :func:`synchronize_exhaustive` is the exact twin for few views."""
    v, _, n = logp.shape
    best, best_score = torch.zeros(v, dtype=torch.long), None
    for r in range(v):
        a = torch.remainder(logp[r].argmax(-1), n)
        a[r] = 0
        a = torch.remainder(a - a[0], n)
        for _ in range(sweeps):
            changed = False
            for k in range(1, v):
                new = int(_view_scores(logp, a, k).argmax())
                changed |= new != int(a[k])
                a[k] = new
            if not changed:
                break
        score = _total(logp, a)
        if best_score is None or score > best_score:
            best, best_score = a.clone(), score
    cond = torch.stack([_view_scores(logp, best, k).softmax(-1) for k in range(v)])
    cond[0] = F.one_hot(torch.tensor(0), n).to(cond)
    return best, cond


def synchronize_exhaustive(logp: Tensor) -> Tensor:
    """Slow twin of :func:`synchronize`'s bins: every assignment of V-1 azimuth bins scored (A^(V-1) of them)."""
    import itertools

    v, _, n = logp.shape
    best, best_score = None, None
    for rest in itertools.product(range(n), repeat=v - 1):
        a = torch.tensor((0, *rest))
        score = _total(logp, a)
        if best_score is None or score > best_score:
            best, best_score = a, score
    return best


def decode_synchronized(out: OrbitPoseOutput, cfg: OrbitPoseConfig) -> OrbitAngles:
    """Angles of one object from :meth:`OrbitPoseNet.all_pair_logits`: azimuths from :func:`synchronize` (bin
    centres refined by the conditional distribution's circular mean around the bin), elevation and radius as
    :func:`decode` reads them (with an elevation-difference head, the elevations combined with every pair's
    difference reading, :func:`combine_elevations`); the confidence is the conditional mass within one bin of
    the chosen one."""
    v = out.log_radius.shape[1]
    single = decode(
        OrbitPoseOutput(out.elevation_logits, out.log_radius, out.elevation_logits.new_zeros(1, v, cfg.azimuth_bins)),
        cfg,
    )
    if v == 1:
        return single
    if out.elevation_delta_logits is not None:
        single.elevation_rad = combine_elevations(out.elevation_logits[0], out.elevation_delta_logits, cfg)[None]
    _, cond = synchronize(out.azimuth_logits.log_softmax(-1))
    azimuth = circular_mode(cond, cfg.azimuth_centres_rad)
    conf = window_confidence(cond)
    azimuth[0], conf[0] = 0.0, 1.0
    return OrbitAngles(azimuth[None], single.elevation_rad, single.radius, conf[None])


# --- angles -> cameras --------------------------------------------------------------------------------


def world_from_cam_orbit(azimuth_rad: Tensor, elevation_rad: Tensor, radius: Tensor) -> Tensor:
    """OpenCV ``world_from_cam`` [..., 4, 4] of zero-roll cameras looking at the origin from orbit angles
    (torch twin of ``core.frames.look_at_world_from_cam_cv(orbit_eye_world(r, el, az), 0)``)."""
    ce, se = elevation_rad.cos(), elevation_rad.sin()
    ca, sa = azimuth_rad.cos(), azimuth_rad.sin()
    eye = radius[..., None] * torch.stack([ce * ca, ce * sa, se], -1)
    z = -torch.stack([ce * ca, ce * sa, se], -1)  # forward, towards the origin
    x = torch.stack([-sa, ca, torch.zeros_like(sa)], -1)  # right = forward x up(+Z), normalized
    y = torch.cross(z, x, dim=-1)  # down
    out = torch.zeros(*azimuth_rad.shape, 4, 4, dtype=azimuth_rad.dtype, device=azimuth_rad.device)
    out[..., :3, 0], out[..., :3, 1], out[..., :3, 2], out[..., :3, 3] = x, y, z, eye
    out[..., 3, 3] = 1.0
    return out


def cam0_from_cam_from_orbit(angles: OrbitAngles) -> Tensor:
    """[B, V, 4, 4] ``cam0_from_cam`` of every view from decoded orbit angles (view 0 the identity)."""
    w = world_from_cam_orbit(angles.azimuth_rad, angles.elevation_rad, angles.radius)  # [B, V, 4, 4]
    return torch.linalg.inv(w[:, :1]) @ w


def pair_rotation_errors_deg(cam0_from_cam_pred: Tensor, cam0_from_cam_gt: Tensor) -> Tensor:
    """[B, V(V-1)/2] angle (deg) between predicted and true relative rotations of every view pair i < j
    (``metrics.camera_errors``' pair errors, batched in torch for the training loop's validation)."""
    v = cam0_from_cam_pred.shape[1]
    i, j = torch.triu_indices(v, v, 1)
    rp, rg = cam0_from_cam_pred[..., :3, :3], cam0_from_cam_gt[..., :3, :3]
    rel_p = rp[:, i].transpose(-1, -2) @ rp[:, j]
    rel_g = rg[:, i].transpose(-1, -2) @ rg[:, j]
    d = rel_p.transpose(-1, -2) @ rel_g
    cos = ((d.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0).clamp(-1.0, 1.0)
    return torch.rad2deg(torch.arccos(cos))
