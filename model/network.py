"""The pose-free feed-forward reconstruction network: 1..N images -> 3D Gaussians in view 0's camera frame.

Reading order (nanoGPT style, top to bottom):

1. A shared per-view patch encoder (conv ``patch x patch``) plus fixed 2D sin-cos position embeddings, and a
   learned camera token prepended to every view's tokens. The encoder sees RGB (+ extra sensor channels) and,
   by default, a background-difference channel (:func:`background_difference`).
2. A learned *view-role* embedding: row 0 is added to every token of the reference view (input view 0),
   row 1 to every token of the other views. Nothing else tells views apart, so the network is exactly
   equivariant to permutations of views 1..V-1 (attention without cross-view positions).
3. ``depth`` pairs of transformer blocks alternating **frame attention** (tokens of one view) and **global
   attention** (tokens of all views together), VGGT-style.
4. Dense heads: each patch token is linearly unpatchified to ``patch^2`` feature pixels, plus the output of a
   small convolutional U-Net over the image (:class:`DetailBranch`), concatenated with the input image and refined by two 3x3 convolutions into, per pixel: a 3D point in **the view's own**
   OpenCV camera frame (depth along the pixel ray plus a small lateral offset) + confidence, a unit normal
   (own frame), a foreground logit, and Gaussian scale / rotation / opacity / colour.
5. A camera head on each view's camera token: ``cam0_from_cam`` (rotation quaternion + translation; view 0 is
   forced to the identity) and the focal length as a fraction of image width (principal point at the centre).
   Points, normals and Gaussian rotations in view 0's frame are the own-frame ones moved by ``cam0_from_cam``
   (:func:`with_poses` recomposes them for other poses, e.g. test-time registered ones). Geometry and pose
   are separate outputs on purpose: own-frame geometry is single-view and learnable, the relative pose of
   unposed views is the hard part; known poses replace it at inference (model/reconstruction/hull_fusion.py).
5b. With ``shared_points`` (DUSt3R's shared-frame point map): each patch token is also unpatchified into every
   pixel's point in **view 0's** frame (an offset from the camera head's placement) and a confidence, and each
   view's ``cam0_from_cam`` is the weighted Procrustes fit of its own-frame points onto those
   (:func:`procrustes_cam0_from_cam`, closed form, no gradient): every pixel supervises the pose through the
   shared-point loss, so it cannot collapse to one mean camera the way the camera token's pose did.
6. ``num_queries`` learned 3D query tokens that cross-attend to all view tokens (and self-attend) and each
   emit ``gaussians_per_query`` Gaussians anywhere in space, placed relative to the object's anchor (the
   foreground-weighted mean of view 0's points): this is how surfaces no input view sees get Gaussians.

All activations are in :class:`ReconOutput`; :func:`pixel_gaussian_set` flattens one batch item into a
:class:`polysense.model.gaussians.GaussianSet`.
"""

from __future__ import annotations

import dataclasses
import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from polysense.model.gaussians import GaussianSet, quat_wxyz_to_matrix

#: Per-pixel head channels: point 3, confidence 1, normal 3, fg 1, scale 3, quat 4, opacity 1, colour 3.
PIXEL_CHANNELS = 19
#: Per-query-Gaussian channels: offset 3, scale 3, quat 4, opacity 1, colour 3.
QUERY_CHANNELS = 14


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Architecture of :class:`ReconNet` (saved as JSON beside every checkpoint)."""

    image_size: int = 64
    """Square input side in pixels (inference resizes/pads inputs to it)."""
    in_channels: int = 3
    """Input channels: 3 (sRGB) plus extra sensor channels (see model/training/data.py)."""
    patch: int = 8
    """Patch side in pixels (image_size / patch tokens per side)."""
    dim: int = 192
    """Token width."""
    heads: int = 6
    """Attention heads (dim must be divisible by it)."""
    depth: int = 3
    """Number of (frame attention, global attention) block pairs."""
    mlp_ratio: float = 4.0
    """Hidden width of the MLPs relative to dim."""
    head_hidden: int = 32
    """Feature channels of the dense (per pixel) head."""
    num_queries: int = 128
    """Learned 3D query tokens."""
    gaussians_per_query: int = 4
    """Gaussians emitted by each query token."""
    query_layers: int = 2
    """Cross-attention layers of the query decoder."""
    depth_prior: float = 1.85
    """Initial z (first camera frame) of predicted points: the generator's mean camera radius."""
    focal_frac_prior: float = 1.094
    """Initial fx / width: 0.5 / tan(49.1 deg / 2), the generator's default lens."""
    pixel_max_scale: float = 0.05
    """Largest standard deviation of a pixel Gaussian (object units; the object's bbox side is 1)."""
    query_max_scale: float = 0.08
    """Largest standard deviation of a query Gaussian."""
    background_cue: bool = True
    """Add one internal input channel: each pixel's colour distance (max over RGB) to the image's border colour
    (the median of its outermost pixels), i.e. a background-difference cue for object-centric captures. A
    3x3 convolution cannot tell the background colour (random in training), the border can."""
    detail_channels: tuple[int, ...] = (16, 32, 64)
    """Convolutional detail branch (a small U-Net): channels at full, 1/2 and 1/4 input resolution. Its
    decoder starts from the transformer's patch features and adds image-resolution skips, so boundaries,
    foreground and depth relief are not limited to what one linear unpatchify of an 8x8-pixel token can
    draw. Empty: no branch (the dense head sees the image only through two 3x3 convolutions)."""
    surfel_thickness: float = 0.1
    """Pixel Gaussians are surfels: their rotation comes from the predicted (supervised) normal, the normal
    being the Gaussian's z axis, and their sigma along it is this x the smaller in-plane sigma. 0: rotations
    from the quaternion head and three predicted sigmas, as checkpoints before this option had. Nothing
    supervises the quaternion head, and the scale loss pulls all three sigmas to ~0.7 pixel footprints, so
    those Gaussians came out as isotropic blobs with a random thin axis: the merge's planarity test
    (model/reconstruction/merge.py) could never pass on them, and their axes were no normals (49 deg error against 28 deg
    for the normal head)."""

    shared_points: bool = False
    """A second per-pixel point map: every view's pixels in the *reference view's* frame (DUSt3R's shared-frame
    point map), unpatchified linearly from each patch token, with its own confidence. Each view's pose is then
    the weighted Procrustes fit of its own-frame points onto it (closed form, :func:`procrustes_cam0_from_cam`),
    so every pixel supervises the relative pose and nothing can collapse to one mean camera. False: the pose is
    the camera token's (checkpoints before this option)."""

    def __post_init__(self) -> None:
        if self.image_size % self.patch:
            raise ValueError(f"ModelConfig: image_size {self.image_size} is not a multiple of patch {self.patch}")
        if self.dim % self.heads:
            raise ValueError(f"ModelConfig: dim {self.dim} is not divisible by heads {self.heads}")
        if self.detail_channels and self.patch % (1 << (len(self.detail_channels) - 1)):
            raise ValueError(
                f"ModelConfig: patch {self.patch} is not divisible by 2**{len(self.detail_channels) - 1} "
                f"(detail_channels {self.detail_channels})"
            )


@dataclasses.dataclass
class ReconOutput:
    """Activated network outputs for a batch of B items with V views at H x W (frame: view 0's OpenCV camera)."""

    points_own: Tensor  # [B, V, H, W, 3] per-pixel 3D point in the view's own camera frame
    normals_own: Tensor  # [B, V, H, W, 3] unit normals, own camera frame
    pixel_quats_own_wxyz: Tensor  # [B, V, H, W, 4] Gaussian rotations, own camera frame
    points_cam0: Tensor  # [B, V, H, W, 3] = cam0_from_cam @ points_own
    confidence: Tensor  # [B, V, H, W] >= 1 (DUSt3R-style 1 + exp)
    normals_cam0: Tensor  # [B, V, H, W, 3] unit normals, view 0's frame
    fg_logit: Tensor  # [B, V, H, W] foreground logit
    pixel_scales: Tensor  # [B, V, H, W, 3] Gaussian sigma
    pixel_quats_wxyz: Tensor  # [B, V, H, W, 4] unit quaternions, view 0's frame
    pixel_opacity: Tensor  # [B, V, H, W] in (0, 1)
    pixel_rgb: Tensor  # [B, V, H, W, 3] in (0, 1)
    cam0_from_cam: Tensor  # [B, V, 4, 4] rigid; view 0 is the identity
    focal_frac: Tensor  # [B, V] fx / image width (fy = fx, principal point at the centre)
    query_means: Tensor  # [B, Q*G, 3]
    query_scales: Tensor  # [B, Q*G, 3]
    query_quats_wxyz: Tensor  # [B, Q*G, 4]
    query_opacity: Tensor  # [B, Q*G]
    query_rgb: Tensor  # [B, Q*G, 3]
    points_shared: Tensor | None = None  # [B, V, H, W, 3] every pixel in view 0's frame (shared_points models)
    shared_confidence: Tensor | None = None  # [B, V, H, W] >= 1, confidence of points_shared
    K_model_px: Tensor | None = None  # [B, V, 3, 3] given intrinsics on the H x W grid (with_intrinsics); None: the
    # network's own (fx = fy = focal_frac x W, principal point at the centre)

    @property
    def fg_prob(self) -> Tensor:  # [B, V, H, W]
        return torch.sigmoid(self.fg_logit)


def sincos_pos_embed_2d(h: int, w: int, dim: int, device: torch.device) -> Tensor:
    """Fixed 2D sin-cos position embedding [h*w, dim] (resolution independent, no parameters)."""
    quarter = dim // 4
    freqs = torch.exp(-math.log(10000.0) * torch.arange(quarter, device=device) / quarter)
    ys, xs = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    ay = ys.flatten()[:, None].float() * freqs[None]
    ax = xs.flatten()[:, None].float() * freqs[None]
    emb = torch.cat([ay.sin(), ay.cos(), ax.sin(), ax.cos()], -1)
    return F.pad(emb, (0, dim - emb.shape[1]))


def background_difference(rgb: Tensor) -> Tensor:
    """[N, 1, H, W]: max over channels of |rgb - border colour|, the border colour being the per-channel median
    of the image's outermost rows and columns (rgb [N, 3, H, W] in [0, 1])."""
    border = torch.cat([rgb[..., 0, :], rgb[..., -1, :], rgb[..., :, 0], rgb[..., :, -1]], -1)  # [N, 3, 2H+2W]
    bg = border.median(-1).values[..., None, None]
    return (rgb - bg).abs().amax(1, keepdim=True)


class Attention(nn.Module):
    """Multi-head attention through ``scaled_dot_product_attention`` (self- or cross-)."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor, context: Tensor | None = None) -> Tensor:  # x [B, T, D], context [B, S, D]
        context = x if context is None else context
        b, t, d = x.shape
        hd = d // self.heads
        q = self.q(x).view(b, t, self.heads, hd).transpose(1, 2)  # [B, h, T, hd]
        k, v = self.kv(context).view(b, context.shape[1], 2, self.heads, hd).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v)  # [B, h, T, hd]
        return self.proj(y.transpose(1, 2).reshape(b, t, d))


class Block(nn.Module):
    """Pre-norm transformer block (self-attention + MLP)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = Attention(dim, heads)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class QueryLayer(nn.Module):
    """Query tokens: cross-attention to all view tokens, self-attention among queries, MLP."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm_q, self.norm_ctx, self.norm_s, self.norm_m = (nn.LayerNorm(dim) for _ in range(4))
        self.cross = Attention(dim, heads)
        self.self_attn = Attention(dim, heads)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def forward(self, q: Tensor, context: Tensor) -> Tensor:  # q [B, Q, D], context [B, S, D]
        q = q + self.cross(self.norm_q(q), self.norm_ctx(context))
        q = q + self.self_attn(self.norm_s(q))
        return q + self.mlp(self.norm_m(q))


class DetailBranch(nn.Module):
    """Small U-Net over one view: an image encoder at 1, 1/2, 1/4 ... resolution and a decoder that starts from
    the patch-token grid (upsampled) and adds the encoder's skips level by level. Its output is added to the
    dense head's features through a zero-initialized 1x1 convolution (a freshly added branch leaves the
    network's function unchanged)."""

    def __init__(self, in_channels: int, token_dim: int, channels: tuple[int, ...], out_channels: int) -> None:
        super().__init__()
        self.enc = nn.ModuleList()
        prev = in_channels
        for i, c in enumerate(channels):
            self.enc.append(
                nn.Sequential(
                    nn.Conv2d(prev, c, 3, stride=1 if i == 0 else 2, padding=1),
                    nn.GELU(),
                    nn.Conv2d(c, c, 3, padding=1),
                    nn.GELU(),
                )
            )
            prev = c
        self.from_tokens = nn.Conv2d(token_dim, channels[-1], 1)
        self.dec = nn.ModuleList(nn.Sequential(nn.Conv2d(c, c, 3, padding=1), nn.GELU()) for c in channels)
        self.up = nn.ModuleList(nn.Conv2d(channels[i + 1], channels[i], 1) for i in range(len(channels) - 1))
        self.out = nn.Conv2d(channels[0], out_channels, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: Tensor, token_grid: Tensor) -> Tensor:  # x [N, C, H, W], token_grid [N, D, h, w]
        skips = []
        for enc in self.enc:
            x = enc(x)
            skips.append(x)
        y = F.interpolate(self.from_tokens(token_grid), size=skips[-1].shape[-2:], mode="bilinear", align_corners=False)
        y = self.dec[-1](y + skips[-1])
        for i in range(len(skips) - 2, -1, -1):
            y = F.interpolate(self.up[i](y), size=skips[i].shape[-2:], mode="bilinear", align_corners=False)
            y = self.dec[i](y + skips[i])
        return self.out(y)


class ReconNet(nn.Module):
    """See the module docstring. ``forward(images [B, V, C, H, W]) -> ReconOutput``."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d, p = cfg.dim, cfg.patch
        c_in = cfg.in_channels + int(cfg.background_cue)
        self.patch_embed = nn.Conv2d(c_in, d, kernel_size=p, stride=p)
        self.camera_token = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.view_role = nn.Parameter(torch.randn(2, d) * 0.02)  # row 0: reference view, row 1: other views
        self.frame_blocks = nn.ModuleList(Block(d, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.depth))
        self.global_blocks = nn.ModuleList(Block(d, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(d)
        # dense head
        hh = cfg.head_hidden
        self.unpatch = nn.Linear(d, p * p * hh)
        self.refine1 = nn.Conv2d(hh + c_in, hh, 3, padding=1)
        self.refine2 = nn.Conv2d(hh, hh, 3, padding=1)
        self.pixel_out = nn.Conv2d(hh, PIXEL_CHANNELS, 1)
        self.detail = DetailBranch(c_in, d, tuple(cfg.detail_channels), hh) if cfg.detail_channels else None
        # camera head: quat 4, translation 3, log focal 1
        self.camera_head = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, 8))
        # shared-frame point map: per pixel an offset (3) from the camera-head placement + confidence (1)
        self.shared_unpatch = nn.Linear(d, p * p * 4) if cfg.shared_points else None
        # 3D queries
        self.queries = nn.Parameter(torch.randn(cfg.num_queries, d) * 0.02)
        self.query_base_pos = nn.Parameter(torch.rand(cfg.num_queries, 3) - 0.5)  # object units around anchor
        self.query_pos_embed = nn.Linear(3, d)
        self.query_layers = nn.ModuleList(QueryLayer(d, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.query_layers))
        self.query_norm = nn.LayerNorm(d)
        self.query_out = nn.Linear(d, cfg.gaussians_per_query * QUERY_CHANNELS)
        for lin in (self.pixel_out, self.query_out, self.camera_head[-1], self.shared_unpatch):
            if lin is None:
                continue
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)
        with torch.no_grad():  # spread the G Gaussians of a query a little at init
            self.query_out.bias.view(cfg.gaussians_per_query, QUERY_CHANNELS)[:, :3] = (
                torch.randn(cfg.gaussians_per_query, 3, generator=torch.Generator().manual_seed(0)) * 0.05
            )

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def forward(self, images: Tensor) -> ReconOutput:
        cfg = self.cfg
        if images.ndim != 5 or images.shape[2] != cfg.in_channels:
            raise ValueError(
                f"model/network.py: expected images [B, V, {cfg.in_channels}, H, W], got {tuple(images.shape)}"
            )
        b, v, c, H, W = images.shape
        p = cfg.patch
        if H % p or W % p:
            raise ValueError(f"model/network.py: image size {H}x{W} is not a multiple of patch {p}")
        h, w = H // p, W // p
        x_in = images.reshape(b * v, c, H, W)
        x_norm = torch.cat([x_in[:, :3] * 2.0 - 1.0, x_in[:, 3:]], 1)
        if cfg.background_cue:
            x_norm = torch.cat([x_norm, 2.0 * background_difference(x_in[:, :3])], 1)

        # 1-2. tokens [B*V, 1 + h*w, D]
        tok = self.patch_embed(x_norm).flatten(2).transpose(1, 2) + sincos_pos_embed_2d(h, w, cfg.dim, images.device)
        tok = torch.cat([self.camera_token.expand(b * v, 1, cfg.dim), tok], 1)
        role = torch.ones(v, dtype=torch.long, device=images.device)
        role[0] = 0
        tok = (tok.view(b, v, -1, cfg.dim) + self.view_role[role][None, :, None, :]).view(b * v, -1, cfg.dim)
        n_tok = tok.shape[1]

        # 3. alternating frame / global attention
        for frame_blk, global_blk in zip(self.frame_blocks, self.global_blocks):
            tok = frame_blk(tok)  # [B*V, T, D]
            tok = global_blk(tok.reshape(b, v * n_tok, cfg.dim)).reshape(b * v, n_tok, cfg.dim)
        tok = self.norm(tok)
        cam_tok, patch_tok = tok[:, 0], tok[:, 1:]

        # 4. dense head: unpatchify [B*V, h*w, p*p*hh] -> [B*V, hh, H, W]
        hh = cfg.head_hidden
        feat = self.unpatch(patch_tok).view(b * v, h, w, p, p, hh).permute(0, 5, 1, 3, 2, 4).reshape(b * v, hh, H, W)
        if self.detail is not None:
            feat = feat + self.detail(x_norm, patch_tok.transpose(1, 2).reshape(b * v, cfg.dim, h, w))
        feat = F.gelu(self.refine1(torch.cat([feat, x_norm], 1)))
        feat = F.gelu(self.refine2(feat))
        raw = self.pixel_out(feat).permute(0, 2, 3, 1).reshape(b, v, H, W, PIXEL_CHANNELS)

        # 5. cameras
        cam_raw = self.camera_head(cam_tok).view(b, v, 8)
        is_ref = (torch.arange(v, device=images.device) == 0).view(1, v, 1)
        quat = cam_raw[..., :4] + torch.tensor([1.0, 0, 0, 0], device=images.device)
        quat = torch.where(is_ref, torch.tensor([1.0, 0, 0, 0], device=images.device) + 0 * quat, quat)
        trans = torch.where(is_ref, 0 * cam_raw[..., 4:7], cam_raw[..., 4:7])
        cam0_from_cam = torch.zeros(b, v, 4, 4, device=images.device, dtype=images.dtype)
        cam0_from_cam[..., :3, :3] = quat_wxyz_to_matrix(quat)
        cam0_from_cam[..., :3, 3] = trans
        cam0_from_cam[..., 3, 3] = 1.0
        focal_frac = cfg.focal_frac_prior * torch.exp(cam_raw[..., 7].clamp(-3, 3))

        # per-pixel activations; every view's points start on its own pixel rays at the prior depth
        u = (torch.arange(W, device=images.device) + 0.5 - W / 2) / (cfg.focal_frac_prior * W)
        vv = (torch.arange(H, device=images.device) + 0.5 - H / 2) / (cfg.focal_frac_prior * W)
        ray = torch.stack(
            [u[None, :].expand(H, W), vv[:, None].expand(H, W), torch.ones(H, W, device=images.device)], -1
        )
        z = cfg.depth_prior + raw[..., 2]
        points_own = ray * z[..., None] + torch.cat([raw[..., :2], torch.zeros_like(raw[..., :1])], -1)
        confidence = 1.0 + torch.exp(raw[..., 3].clamp(max=10.0))
        normals_own = F.normalize(raw[..., 4:7] + torch.tensor([0.0, 0.0, -1.0], device=images.device), dim=-1)
        fg_logit = raw[..., 7]
        pixel_scales = cfg.pixel_max_scale * torch.sigmoid(raw[..., 8:11] - 1.0)
        if cfg.surfel_thickness > 0:
            quats_own = surfel_quats_wxyz(normals_own)
            thin = cfg.surfel_thickness * pixel_scales[..., :2].amin(-1, keepdim=True)
            pixel_scales = torch.cat([pixel_scales[..., :2], thin], -1)
        else:
            quats_own = F.normalize(raw[..., 11:15] + torch.tensor([1.0, 0, 0, 0], device=images.device), dim=-1)
        points_shared = shared_conf = None
        if self.shared_unpatch is not None:
            # 5b. shared frame: the camera head's placement plus a per-pixel offset (zero for view 0, whose
            # frame it is); the pose is the Procrustes fit onto it (no gradient: the point term trains it)
            sraw = self.shared_unpatch(patch_tok).view(b, v, h, w, p, p, 4).permute(0, 1, 2, 4, 3, 5, 6)
            sraw = sraw.reshape(b, v, H, W, 4)
            placed, _, _ = compose_cam0(points_own, normals_own, quats_own, cam0_from_cam)
            points_shared = placed + torch.where(is_ref[..., None, None], 0.0, sraw[..., :3])
            shared_conf = 1.0 + torch.exp(sraw[..., 3].clamp(max=10.0))
            with torch.no_grad():
                weight = torch.sigmoid(raw[..., 7]) * shared_conf
                cam0_from_cam = procrustes_cam0_from_cam(points_own, points_shared, weight)
        points, normals, pixel_quats = compose_cam0(points_own, normals_own, quats_own, cam0_from_cam)
        pixel_opacity = torch.sigmoid(raw[..., 15] + 2.0)
        rgb_in = x_in[:, :3].permute(0, 2, 3, 1).reshape(b, v, H, W, 3).clamp(0.01, 0.99)
        pixel_rgb = torch.sigmoid(torch.logit(rgb_in) + raw[..., 16:19])

        # 6. query Gaussians around the anchor (fg-weighted mean of view 0's points, detached)
        w0 = torch.sigmoid(fg_logit[:, 0]).detach().flatten(1) + 1e-6  # [B, H*W]
        anchor = (points[:, 0].detach().flatten(1, 2) * w0[..., None]).sum(1) / w0.sum(1, keepdim=True)  # [B, 3]
        q = (self.queries + self.query_pos_embed(self.query_base_pos))[None].expand(b, -1, -1)
        context = tok.reshape(b, v * n_tok, cfg.dim)
        for layer in self.query_layers:
            q = layer(q, context)
        g = cfg.gaussians_per_query
        qraw = self.query_out(self.query_norm(q)).view(b, cfg.num_queries, g, QUERY_CHANNELS)
        query_means = anchor[:, None, None, :] + self.query_base_pos[None, :, None, :] + qraw[..., :3]
        query_scales = cfg.query_max_scale * torch.sigmoid(qraw[..., 3:6] - 1.0)
        query_quats = F.normalize(qraw[..., 6:10] + torch.tensor([1.0, 0, 0, 0], device=images.device), dim=-1)
        query_opacity = torch.sigmoid(qraw[..., 10])
        query_rgb = torch.sigmoid(qraw[..., 11:14])
        flat = lambda t: t.reshape(b, cfg.num_queries * g, *t.shape[3:])  # noqa: E731
        return ReconOutput(
            points_own=points_own,
            normals_own=normals_own,
            pixel_quats_own_wxyz=quats_own,
            points_cam0=points,
            confidence=confidence,
            normals_cam0=normals,
            fg_logit=fg_logit,
            pixel_scales=pixel_scales,
            pixel_quats_wxyz=pixel_quats,
            pixel_opacity=pixel_opacity,
            pixel_rgb=pixel_rgb,
            cam0_from_cam=cam0_from_cam,
            focal_frac=focal_frac,
            query_means=flat(query_means),
            query_scales=flat(query_scales),
            query_quats_wxyz=flat(query_quats),
            query_opacity=flat(query_opacity),
            query_rgb=flat(query_rgb),
            points_shared=points_shared,
            shared_confidence=shared_conf,
        )


def quat_mul_wxyz(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product a * b of quaternions [..., 4] (w, x, y, z)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def matrix_to_quat_wxyz(R: Tensor) -> Tensor:
    """Unit quaternions [..., 4] (w >= 0) of rotation matrices [..., 3, 3] (Shepperd's method: each of the four
    formulas divides by the largest of 1 + tr, 1 + 2 R_ii - tr, and the best-conditioned one is kept, so half
    turns, where w = 0, come out right too)."""
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    d = torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    r = 0.5 * torch.sqrt(d.clamp_min(1e-12))  # the component each formula solves for first
    f = 0.25 / r
    cand = torch.stack(
        [
            torch.stack([r[..., 0], (m21 - m12) * f[..., 0], (m02 - m20) * f[..., 0], (m10 - m01) * f[..., 0]], -1),
            torch.stack([(m21 - m12) * f[..., 1], r[..., 1], (m01 + m10) * f[..., 1], (m02 + m20) * f[..., 1]], -1),
            torch.stack([(m02 - m20) * f[..., 2], (m01 + m10) * f[..., 2], r[..., 2], (m12 + m21) * f[..., 2]], -1),
            torch.stack([(m10 - m01) * f[..., 3], (m02 + m20) * f[..., 3], (m12 + m21) * f[..., 3], r[..., 3]], -1),
        ],
        -2,
    )  # [..., 4 formulas, 4]
    best = d.argmax(-1)[..., None, None].expand(*d.shape[:-1], 1, 4)
    q = torch.gather(cand, -2, best).squeeze(-2)
    q = torch.where(q[..., :1] < 0, -q, q)
    return F.normalize(q, dim=-1)


def surfel_quats_wxyz(normals: Tensor) -> Tensor:
    """Unit quaternions [..., 4] of rotations whose z axis is ``normals`` [..., 3] (unit): a half turn about x
    (z -> -z), then the shortest arc from -z to the normal, (1 - n_z, n_y, -n_x, 0) normalized. Pixel normals
    face the camera (about -z), far from the arc's one singular direction (+z: the identity is used there).
    Quaternions directly, since a matrix -> quaternion conversion loses the sign near half turns."""
    nx, ny, nz = normals.unbind(-1)
    arc = F.normalize(torch.stack([1.0 - nz, ny, -nx, torch.zeros_like(nz)], -1), dim=-1)
    flip = torch.tensor([0.0, 1.0, 0.0, 0.0], device=normals.device, dtype=normals.dtype).expand_as(arc)
    ident = torch.tensor([1.0, 0.0, 0.0, 0.0], device=normals.device, dtype=normals.dtype).expand_as(arc)
    return torch.where((1.0 - nz)[..., None] < 1e-6, ident, quat_mul_wxyz(arc, flip))


def procrustes_cam0_from_cam(points_own: Tensor, points_cam0: Tensor, weights: Tensor) -> Tensor:
    """Rigid ``cam0_from_cam`` [B, V, 4, 4] minimizing sum_pixels w ||R p_own + t - p_cam0||^2 per view (weighted
    Kabsch: the SVD of the weighted cross-covariance, with the reflection fixed), from points [B, V, H, W, 3]
    and weights [B, V, H, W] >= 0. Solved in float64. View 0 is set to the identity (its own frame is the
    shared one)."""
    b, v = points_own.shape[:2]
    a = points_own.reshape(b, v, -1, 3).double()
    c = points_cam0.reshape(b, v, -1, 3).double()
    w = weights.reshape(b, v, -1).double().clamp_min(0.0) + 1e-12
    ws = w.sum(-1, keepdim=True)
    mean_a = (w[..., None] * a).sum(2) / ws
    mean_c = (w[..., None] * c).sum(2) / ws
    cov = torch.einsum("bvn,bvni,bvnj->bvij", w, a - mean_a[:, :, None], c - mean_c[:, :, None]) / ws[..., None]
    U, _, Vh = torch.linalg.svd(cov)
    flip = torch.sign(torch.linalg.det(Vh.transpose(-1, -2) @ U.transpose(-1, -2)))
    D = torch.diag_embed(torch.stack([torch.ones_like(flip), torch.ones_like(flip), flip], -1))
    R = Vh.transpose(-1, -2) @ D @ U.transpose(-1, -2)
    t = mean_c - torch.einsum("bvij,bvj->bvi", R, mean_a)
    T = torch.zeros(b, v, 4, 4, dtype=torch.float64, device=points_own.device)
    T[..., :3, :3], T[..., :3, 3], T[..., 3, 3] = R, t, 1.0
    T[:, 0] = torch.eye(4, dtype=torch.float64, device=points_own.device)
    return T.to(points_own.dtype)


def compose_cam0(
    points_own: Tensor, normals_own: Tensor, quats_own_wxyz: Tensor, cam0_from_cam: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Own-frame per-pixel points / normals / Gaussian rotations [B, V, H, W, .] moved into view 0's frame."""
    R, t = cam0_from_cam[..., :3, :3], cam0_from_cam[..., :3, 3]  # [B, V, 3, 3], [B, V, 3]
    points = torch.einsum("bvij,bvhwj->bvhwi", R, points_own) + t[:, :, None, None, :]
    normals = torch.einsum("bvij,bvhwj->bvhwi", R, normals_own)
    q = matrix_to_quat_wxyz(R)[:, :, None, None, :].expand_as(quats_own_wxyz)
    return points, normals, quat_mul_wxyz(q, quats_own_wxyz)


def with_poses(out: ReconOutput, cam0_from_cam: Tensor) -> ReconOutput:
    """``out`` with other view poses [B, V, 4, 4]: the view-0-frame pixel outputs are recomposed from the
    own-frame ones (the query Gaussians live in view 0's frame and stay)."""
    cam0_from_cam = cam0_from_cam.to(out.points_own.device, out.points_own.dtype)
    points, normals, quats = compose_cam0(out.points_own, out.normals_own, out.pixel_quats_own_wxyz, cam0_from_cam)
    return dataclasses.replace(
        out, points_cam0=points, normals_cam0=normals, pixel_quats_wxyz=quats, cam0_from_cam=cam0_from_cam
    )


def with_intrinsics(out: ReconOutput, K_model_px: Tensor) -> ReconOutput:
    """``out`` seen through given intrinsics [B, V, 3, 3] on its H x W grid instead of the network's own.

    Each own-frame point keeps the pixel position it projects to under the network's intrinsics, and its depth
    is multiplied by the ratio of the given focal to the network's: what the network reads as a near object
    under its wide field of view is the same object farther away under a narrower one (a crop or a zoom), so
    the object keeps its size. Gaussian scales therefore stay, and so does each pixel's footprint. The
    own-frame normals and rotations are kept (the change of ray direction with a moved principal point is
    not applied to them). Call :func:`with_poses` afterwards to recompose the view-0-frame outputs."""
    K = K_model_px.to(out.points_own.device, out.points_own.dtype)
    W = out.points_own.shape[-2]
    f_net = (out.focal_frac * W)[..., None, None]  # [B, V, 1, 1]
    p = out.points_own
    z = p[..., 2].clamp_min(1e-6)
    u = f_net * p[..., 0] / z + W / 2  # the pixel each point projects to under the network's intrinsics
    v = f_net * p[..., 1] / z + out.points_own.shape[-3] / 2
    fx, fy = K[..., 0, 0][..., None, None], K[..., 1, 1][..., None, None]
    cx, cy = K[..., 0, 2][..., None, None], K[..., 1, 2][..., None, None]
    z_new = p[..., 2] * fx / f_net
    points = torch.stack([(u - cx) / fx * z_new, (v - cy) / fy * z_new, z_new], -1)
    return dataclasses.replace(out, points_own=points, focal_frac=K[..., 0, 0] / W, K_model_px=K)


def pixel_gaussian_set(
    out: ReconOutput, item: int = 0, include_queries: bool = True, min_opacity: float = 0.0
) -> GaussianSet:
    """Flatten batch item ``item`` into a GaussianSet (pixel-aligned Gaussians of every view + query Gaussians).

    Pixel Gaussians: opacity = pixel opacity x foreground probability (background pixels become transparent);
    confidence = the point confidence (>= 1); footprint = depth in the pixel's own predicted camera / focal px.
    Query Gaussians: view_index -1, confidence = their opacity, footprint 0.
    Gaussians with opacity below ``min_opacity`` are dropped.
    """
    v, H, W = out.points_cam0.shape[1:4]
    means = out.points_cam0[item].reshape(-1, 3)
    pts_own = out.points_own[item].reshape(v, -1, 3)
    focal_px = (out.focal_frac[item] * W)[:, None]  # [V, 1]
    footprint = (pts_own[..., 2].abs() / focal_px).reshape(-1)
    opacity = (out.pixel_opacity[item] * out.fg_prob[item]).reshape(-1)
    view_index = torch.arange(v, device=means.device).repeat_interleave(H * W)
    parts = [
        GaussianSet(
            means=means,
            quats_wxyz=out.pixel_quats_wxyz[item].reshape(-1, 4),
            scales=out.pixel_scales[item].reshape(-1, 3),
            opacities=opacity,
            colors_rgb=out.pixel_rgb[item].reshape(-1, 3),
            confidence=out.confidence[item].reshape(-1),
            view_index=view_index,
            footprint=footprint,
        )
    ]
    if include_queries:
        n = out.query_means.shape[1]
        parts.append(
            GaussianSet(
                means=out.query_means[item],
                quats_wxyz=out.query_quats_wxyz[item],
                scales=out.query_scales[item],
                opacities=out.query_opacity[item],
                colors_rgb=out.query_rgb[item],
                confidence=out.query_opacity[item],
                view_index=torch.full((n,), -1, dtype=torch.long, device=means.device),
                footprint=torch.zeros(n, device=means.device),
            )
        )
    gs = GaussianSet.cat(parts)
    if min_opacity > 0:
        gs = gs.index(gs.opacities >= min_opacity)
    return gs
