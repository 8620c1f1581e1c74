"""DefConNet and DePriNet (paper Sec. 3.2 and 3.4), written in plain ``torch.nn``.

- :class:`ResNet18Encoder`: the ResNet-18 of He et al. 2016 without its classifier (``fc``): the same
  layers and parameter count as torchvision's ``resnet18`` minus ``fc`` (11,176,512 parameters),
  randomly initialised (no pretrained weights ship here).
- :class:`MLPDecoder`: 3 fully connected layers with leaky ReLU, hidden width 1024 (Sec. 3.4).
- :class:`DefConNet`: a face-crop and a hand-crop encoder; their 512-d features are concatenated
  (1024-d) and fed to three decoders of the same architecture: face deformation [V*3], face contact
  logits [V], hand contact logits [Vh]. The paper does not say how the decoders see the two
  encoders; here every decoder reads both features. On a window of T frames (Sec. 3.1: T = 5; the
  target frame is the last) each frame goes through the same two encoders and the T per-frame
  1024-d features are concatenated in time order (T * 1024-d) into the decoders (the paper does not
  say how the network sees T frames either); T = 1 is the single-frame network.
- :class:`DePriNet`: a conditional VAE (Sohn et al. 2015): encoder q(Z | J*, Theta) and decoder
  p(J* | Z, Theta), each 3 linear layers with batch norm and ReLU (the last layer of each is linear),
  hidden 128, latent 50. ``sample(cond, n)`` draws depth candidates for Eq. 13;
  :func:`sample_weights` gives their weights (Eq. 14).

Units: the networks take and return metres. Internally DefConNet's deformation decoder predicts in
``displacement_unit`` (1 mm by default) and DePriNet reads and writes joints in ``joint_unit``
(10 cm by default), so that the raw activations are O(1); the paper does not state its units.
"""

from decafsim._optional import require
from decafsim.errors import ShapeError

from .data import check_sequence_length

torch = require("torch")
nn = torch.nn

__all__ = ["BasicBlock", "ResNet18Encoder", "MLPDecoder", "DefConNet", "DePriNet", "sample_weights",
           "load_encoder_weights"]


class BasicBlock(nn.Module):
    """ResNet basic block: two 3x3 convolutions with batch norm, identity or 1x1 projection shortcut."""

    def __init__(self, in_channels: int, channels: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, channels, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, stride=1, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(channels)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or in_channels != channels:
            self.downsample = nn.Sequential(nn.Conv2d(in_channels, channels, 1, stride=stride, bias=False),
                                            nn.BatchNorm2d(channels))

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18Encoder(nn.Module):
    """ResNet-18 feature extractor: image float [B, 3, H, W] in [0, 1] -> features float [B, 512].

    Layers as torchvision's ``resnet18`` (7x7/2 conv, 3x3/2 max pool, 4 stages of 2 basic blocks with
    64/128/256/512 channels, global average pool) without ``fc``. Any H, W >= 32 px works (224 in
    the paper); the input is normalised with the ImageNet mean and standard deviation inside.
    """

    feature_dim = 512

    def __init__(self):
        super().__init__()
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), persistent=False)
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        layers, c = [], 64
        for i, width in enumerate((64, 128, 256, 512)):
            stride = 1 if i == 0 else 2
            layers.append(nn.Sequential(BasicBlock(c, width, stride), BasicBlock(width, width, 1)))
            c = width
        self.layer1, self.layer2, self.layer3, self.layer4 = layers
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        for m in self.modules():  # torchvision's initialisation
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x):
        x = (x - self.mean) / self.std
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return torch.flatten(self.avgpool(x), 1)


class MLPDecoder(nn.Module):
    """3 fully connected layers with leaky ReLU (Sec. 3.4): float [B, in_dim] -> float [B, out_dim].

    Args:
        in_dim, out_dim: input and output widths; hidden: width of the two hidden layers (1024).
        negative_slope: leaky ReLU slope (0.01, Maas et al. 2013).
    """

    def __init__(self, in_dim: int, out_dim: int, *, hidden: int = 1024, negative_slope: float = 0.01):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim, hidden), nn.LeakyReLU(negative_slope),
                                 nn.Linear(hidden, hidden), nn.LeakyReLU(negative_slope),
                                 nn.Linear(hidden, out_dim))

    def forward(self, x):
        return self.net(x)


class DefConNet(nn.Module):
    """Deformation and contact network (Sec. 3.2, 3.4) on a causal window of T frames.

    Args:
        face_vertex_count: head vertices V; hand_vertex_count: hand vertices Vh.
        hidden: decoder hidden width (1024).
        displacement_unit: unit of the deformation decoder's raw output [m] (1e-3: millimetres).
        sequence_length: frames T per prediction (1; the paper feeds T = 5). The outputs are those of
            the window's last frame.

    Temporal design (not given by the paper): the face and hand encoders are shared by the T frames;
    frame j's features are [face_j (512), hand_j (512)], and the decoders read the T of them
    concatenated oldest first, float [B, T * 1024] (the first decoder layer is the learned temporal
    fusion). T = 1 is exactly the single-frame network (same parameter names and shapes, same
    initialisation from the same seed), so single-frame checkpoints load.

    ``forward(face_image, hand_image)`` with images float [B, T, 3, H, W] in [0, 1] (frames oldest
    first; for T = 1 also [B, 3, H, W]) returns a dict: ``displacement`` float [B, V, 3] [m]
    (canonical head frame), ``face_contact_logits`` [B, V], ``hand_contact_logits`` [B, Vh] (contact
    probability = sigmoid of the logit).

    Raises:
        ValueError: ``sequence_length`` not an integer >= 1.
        ShapeError (forward): images of another shape than [B, T, 3, H, W] (or [B, 3, H, W] when
            T = 1), or face and hand batches of different sizes.
    """

    def __init__(self, face_vertex_count: int, hand_vertex_count: int, *, hidden: int = 1024,
                 displacement_unit: float = 1e-3, sequence_length: int = 1):
        super().__init__()
        self.sequence_length = check_sequence_length(sequence_length, where="DefConNet")
        self.face_vertex_count, self.hand_vertex_count = int(face_vertex_count), int(hand_vertex_count)
        self.displacement_unit = float(displacement_unit)
        self.face_encoder = ResNet18Encoder()
        self.hand_encoder = ResNet18Encoder()
        feat = 2 * ResNet18Encoder.feature_dim * self.sequence_length
        self.deformation_decoder = MLPDecoder(feat, 3 * self.face_vertex_count, hidden=hidden)
        self.face_contact_decoder = MLPDecoder(feat, self.face_vertex_count, hidden=hidden)
        self.hand_contact_decoder = MLPDecoder(feat, self.hand_vertex_count, hidden=hidden)

    @torch.no_grad()
    def init_contact_bias(self, face_rate, hand_rate, *, floor: float = 1e-3):
        """Set the contact decoders' output biases to logit(rate) per vertex, each rate clipped to [floor, 1 - floor]:
        at the start the network predicts each vertex's contact frequency (``FrameDataset.contact_rates`` of the
        training frames) instead of 1/2 everywhere, so the first steps of Eq. 1 do not go into learning that
        constant map."""
        for dec, rate, n in ((self.face_contact_decoder, face_rate, self.face_vertex_count),
                             (self.hand_contact_decoder, hand_rate, self.hand_vertex_count)):
            r = torch.as_tensor(rate, dtype=torch.float64).reshape(-1)
            if r.numel() != n:
                raise ShapeError(f"DefConNet.init_contact_bias: {r.numel()} rates for {n} vertices")
            r = r.clamp(float(floor), 1.0 - float(floor))
            bias = dec.net[-1].bias
            bias.copy_(torch.log(r / (1.0 - r)).to(bias.dtype))

    def _frames(self, x, name):
        """[B, T, 3, H, W] (or [B, 3, H, W] when T = 1) -> [B * T, 3, H, W]."""
        T = self.sequence_length
        if T == 1 and x.dim() == 4 and x.shape[1] == 3:
            return x
        if x.dim() != 5 or x.shape[1] != T or x.shape[2] != 3:
            want = "[B, 1, 3, H, W] or [B, 3, H, W]" if T == 1 else f"[B, {T}, 3, H, W]"
            raise ShapeError(f"DefConNet(sequence_length={T}): {name} has shape {list(x.shape)}, expected {want} "
                             f"(the last frame is the target); build the FrameDataset with sequence_length={T}")
        return x.reshape(x.shape[0] * T, *x.shape[2:])

    def forward(self, face_image, hand_image) -> dict:
        if face_image.shape[0] != hand_image.shape[0]:
            raise ShapeError(f"DefConNet: face_image batch {face_image.shape[0]} != hand_image batch "
                             f"{hand_image.shape[0]}; pass the crops of the same frames")
        B = face_image.shape[0]
        f = torch.cat([self.face_encoder(self._frames(face_image, "face_image")),
                       self.hand_encoder(self._frames(hand_image, "hand_image"))], dim=1)
        if self.sequence_length > 1:
            f = f.reshape(B, -1)  # [B * T, 1024] -> [B, T * 1024], frame-major: oldest first
        disp = self.deformation_decoder(f).view(-1, self.face_vertex_count, 3) * self.displacement_unit
        return {"displacement": disp, "face_contact_logits": self.face_contact_decoder(f),
                "hand_contact_logits": self.hand_contact_decoder(f)}


def _mlp_bn(in_dim, hidden, out_dim):
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.BatchNorm1d(hidden), nn.ReLU(),
                         nn.Linear(hidden, hidden), nn.BatchNorm1d(hidden), nn.ReLU(),
                         nn.Linear(hidden, out_dim))


class DePriNet(nn.Module):
    """Depth prior network, a conditional VAE (Sec. 3.3 Eq. 12-14, Sec. 3.4).

    Args:
        condition_dim: length of the conditioning vector Theta (273, see
            :func:`decafsim.learning.data.conditioning_vector`).
        joint_count: hand joints Kh (21).
        hidden: hidden width (128); latent: latent size (50).
        joint_unit: unit of the joints inside the network [m] (0.1: 10 cm; :class:`~decafsim.learning.train.TrainConfig`
            says why).

    ``forward(joints, condition)``: ground-truth joints float [B, Kh, 3] [m] in the canonical face
    frame and Theta float [B, condition_dim] -> dict ``joints`` [B, Kh, 3] [m] (reconstruction),
    ``mu``, ``logvar``, ``z`` [B, latent]. Batch norm needs B >= 2 in training mode.
    """

    def __init__(self, condition_dim: int = 273, joint_count: int = 21, *, hidden: int = 128, latent: int = 50,
                 joint_unit: float = 0.1):
        super().__init__()
        self.condition_dim, self.joint_count, self.latent = int(condition_dim), int(joint_count), int(latent)
        self.joint_unit = float(joint_unit)
        self.encoder = _mlp_bn(3 * self.joint_count + self.condition_dim, hidden, 2 * self.latent)
        self.decoder = _mlp_bn(self.latent + self.condition_dim, hidden, 3 * self.joint_count)

    def encode(self, joints, condition):
        """q(Z | J*, Theta): (mu, logvar), each float [B, latent]."""
        x = torch.cat([joints.reshape(joints.shape[0], -1) / self.joint_unit, condition], dim=1)
        mu, logvar = self.encoder(x).chunk(2, dim=1)
        return mu, logvar

    def decode(self, z, condition):
        """p(J* | Z, Theta): joints float [B, Kh, 3] [m] for latents z [B, latent]."""
        out = self.decoder(torch.cat([z, condition], dim=1))
        return out.view(-1, self.joint_count, 3) * self.joint_unit

    def forward(self, joints, condition, *, generator=None) -> dict:
        mu, logvar = self.encode(joints, condition)
        eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
        z = mu + torch.exp(0.5 * logvar) * eps  # reparameterisation
        return {"joints": self.decode(z, condition), "mu": mu, "logvar": logvar, "z": z}

    @torch.no_grad()
    def sample(self, condition, n: int, *, generator=None):
        """Depth candidates J*_i, i = 1..n, from the decoder with Z ~ N(0, I) (Eq. 13, u = n).

        Args:
            condition: Theta float [B, condition_dim]; n: samples per condition (100 in the paper).
            generator: optional ``torch.Generator`` for reproducible samples.

        Returns:
            (joints float [B, n, Kh, 3] [m], z float [B, n, latent]). Batch norm uses its running
            statistics (evaluation mode) whatever the module's mode; the mode is restored.
        """
        B = condition.shape[0]
        z = torch.randn((B, int(n), self.latent), generator=generator, dtype=condition.dtype, device=condition.device)
        was_training = self.training
        self.eval()
        try:
            cond = condition[:, None, :].expand(B, int(n), self.condition_dim).reshape(B * int(n), -1)
            joints = self.decode(z.reshape(B * int(n), self.latent), cond)
        finally:
            self.train(was_training)
        return joints.view(B, int(n), self.joint_count, 3), z


def sample_weights(z):
    """Weights of the depth candidates (Eq. 14): w_i = 1 - (eta_i - min eta) / (max eta - min eta), eta_i = |Z^i|_1.

    Args:
        z: latents float [..., n, latent]. Returns float [..., n] in [0, 1] (all 1 when every eta is equal).
    """
    eta = z.abs().sum(dim=-1)
    lo, hi = eta.min(dim=-1, keepdim=True).values, eta.max(dim=-1, keepdim=True).values
    span = hi - lo
    return torch.where(span > 0, 1.0 - (eta - lo) / torch.where(span > 0, span, torch.ones_like(span)),
                       torch.ones_like(eta))


def load_encoder_weights(model, path) -> int:
    """Load a local ResNet-18 state dict (torchvision's ``resnet18`` layout, e.g. its ImageNet weights saved with
    ``torch.save(resnet18(weights=...).state_dict(), path)``) into both encoders of a :class:`DefConNet`.

    The classifier (``fc.*``) is ignored; every other tensor must match. Nothing is downloaded: pretrained
    weights are not shipped and cannot be fetched here. Returns the number of tensors loaded per encoder.

    Raises:
        CheckpointError: no such file, not a state dict, or tensors that do not fit ResNet-18.
    """
    import os

    from decafsim.errors import CheckpointError

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CheckpointError(f"{path}: no such weights file; pass a local ResNet-18 state dict (--weights FILE)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises RuntimeError, pickle / zip errors, EOFError ...
        raise CheckpointError(f"{path}: unreadable weights ({type(exc).__name__}: {exc}); save them with "
                              "torch.save(model.state_dict(), path)") from exc
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: holds a {type(state).__name__}, expected a ResNet-18 state dict")
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    for name in ("face_encoder", "hand_encoder"):
        enc = getattr(model, name)
        try:
            enc.load_state_dict(state, strict=True)
        except RuntimeError as exc:
            first = str(exc).splitlines()[0]
            raise CheckpointError(f"{path}: not a ResNet-18 state dict ({first}); use torchvision's resnet18 layout") from exc
    return len(state)
