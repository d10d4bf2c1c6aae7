"""`porepatch.eval.describe` (the built-in gradient-histogram descriptors) against an
independent numpy implementation of SPEC.md §4.6, `psift` against the paper's own code's output
(§4.7), and the invariances PSIFT promises.

The numpy code follows the SPEC text, not the Rust code: octave image, Gaussian pre-smoothing to
the keypoint scale implied by the magnification, central-difference gradients, a Gaussian window,
trilinear votes, normalize–clip–renormalize. `psift-m3` is the 8×8×8 variant with SIFT's
magnification 3 and clip 0.1; `sift`/`rootsift` Lowe's 4×4×8. `psift` is checked against the
descriptors the paper's MATLAB/C code returned for 600 patches (tests/fixtures/psift-official).
"""

import math
from pathlib import Path

import numpy as np
import pytest

import porepatch  # the wheel .ci/run installs: missing, this fails rather than skips
from porepatch.eval import describe

# (octave, cells, orientations, magnification, window σ, clip, root), SPEC.md §4.
CONFIGS = {
    "sift": (1, 4, 8, 3.0, 32.0, 0.2, False),
    "rootsift": (1, 4, 8, 3.0, 32.0, 0.2, True),
    "psift-m3": (0, 8, 8, 3.0, 32.0, 0.1, False),
}


def smooth(img, sigma):
    radius = math.ceil(3 * sigma)
    t = np.arange(-radius, radius + 1, dtype=np.float64)
    k = np.exp(-t * t / (2 * sigma * sigma))
    k /= k.sum()
    n = img.shape[0]
    idx = np.clip(np.arange(n)[:, None] + np.arange(-radius, radius + 1)[None, :], 0, n - 1)
    rows = (img[:, idx] * k).sum(axis=2)  # horizontal, borders replicated
    return (rows[idx, :] * k[None, :, None]).sum(axis=1)  # vertical


def gradients(img):
    gx = np.empty_like(img)
    gy = np.empty_like(img)
    gx[:, 1:-1] = 0.5 * (img[:, 2:] - img[:, :-2])
    gx[:, 0] = img[:, 1] - img[:, 0]
    gx[:, -1] = img[:, -1] - img[:, -2]
    gy[1:-1, :] = 0.5 * (img[2:, :] - img[:-2, :])
    gy[0, :] = img[1, :] - img[0, :]
    gy[-1, :] = img[-1, :] - img[-2, :]
    return gx, gy


def reference(patch, octave, cells, orientations, magnif, window, clip, root):
    img = patch.astype(np.float64)
    if octave == 1:
        img = img.reshape(32, 2, 32, 2).mean(axis=(1, 3))
    side = img.shape[0]
    scale = 2**octave
    sigma_k = 64.0 / (magnif * cells)
    pre = math.sqrt(sigma_k**2 - (0.5 * scale) ** 2) / scale
    img = smooth(img, pre)
    gx, gy = gradients(img)
    mag = np.hypot(gx, gy)
    theta = np.mod(np.arctan2(gy, gx), 2 * np.pi) * orientations / (2 * np.pi)
    centre = (side - 1) / 2
    coords = np.arange(side)
    g = np.exp(-((coords - centre) ** 2) / (2 * (window / scale) ** 2))
    width = side / cells
    b = (coords + 0.5) / width - 0.5
    hist = np.zeros((cells, cells, orientations))
    for y in range(side):
        for x in range(side):
            t = theta[y, x]
            o0 = min(int(math.floor(t)), orientations - 1)
            fo = t - o0
            for cy, wy in ((math.floor(b[y]), 1 - (b[y] - math.floor(b[y]))), (math.floor(b[y]) + 1, b[y] - math.floor(b[y]))):
                for cx, wx in ((math.floor(b[x]), 1 - (b[x] - math.floor(b[x]))), (math.floor(b[x]) + 1, b[x] - math.floor(b[x]))):
                    if not (0 <= cy < cells and 0 <= cx < cells):
                        continue
                    w = mag[y, x] * g[x] * g[y] * wy * wx
                    hist[cy, cx, o0] += w * (1 - fo)
                    hist[cy, cx, (o0 + 1) % orientations] += w * fo
    v = hist.ravel()
    n = np.linalg.norm(v)
    if n > 0:
        v = v / n
        v = np.minimum(v, clip)
        v = v / np.linalg.norm(v)
    if root and v.sum() > 0:
        v = np.sqrt(v / v.sum())
    return v


def textured_patches(n, seed):
    """Smooth random texture with dark pore-like blobs: gradients in every direction."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:64, 0:64] + 0.5
    out = np.empty((n, 64, 64), np.uint8)
    for i in range(n):
        img = 140 + 25 * np.sin(xx / rng.uniform(4, 12) + rng.uniform(0, 6)) * np.cos(yy / rng.uniform(5, 14))
        for _ in range(12):
            cx, cy, s = rng.uniform(4, 60), rng.uniform(4, 60), rng.uniform(1, 3)
            img -= 50 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s * s))
        img += rng.normal(0, 3, img.shape)
        out[i] = np.clip(np.rint(img), 0, 255)
    return out


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_equals_an_independent_numpy_implementation(name):
    patches = textured_patches(6, seed=len(name))
    got = describe(patches, name)
    dim = CONFIGS[name][1] ** 2 * CONFIGS[name][2]
    assert got.shape == (6, dim) and got.dtype == np.float32
    for p, g in zip(patches, got):
        want = reference(p, *CONFIGS[name])
        assert np.abs(g - want).max() < 2e-4, f"{name}: max |Δ| {np.abs(g - want).max()}"
        assert abs(np.linalg.norm(g) - 1) < 1e-4


FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "psift-official"


def test_psift_equals_the_papers_code():
    patches = np.fromfile(FIXTURE / "patches.u8", np.uint8).reshape(600, 64, 64)
    want = np.fromfile(FIXTURE / "official.f32", "<f4").reshape(600, 512)
    got = describe(patches, "psift")
    assert got.shape == (600, 512) and got.dtype == np.float32
    unit = lambda v: v / np.linalg.norm(v, axis=1, keepdims=True)
    cos = (unit(got.astype(np.float64)) * unit(want.astype(np.float64))).sum(axis=1)
    assert cos.min() >= 0.999, cos.min()
    assert np.abs(unit(got) - unit(want)).max() <= 1e-3
    # Not the family of §4.6: psift-m3 on the same patches is another descriptor.
    other = describe(patches[:10], "psift-m3")
    assert (unit(other) * unit(want[:10])).sum(axis=1).max() < 0.95


def test_psift_invariances():
    p = textured_patches(4, seed=11).astype(np.int32)
    base = describe(p.astype(np.uint8), "psift")
    # Brightness offset: gradients unchanged (no clipping at 0 or 255 for these patches).
    shifted = describe(np.clip(p + 20, 0, 255).astype(np.uint8), "psift")
    assert (p + 20).max() <= 255
    assert np.abs(shifted - base).max() < 1e-4
    # Contrast: gradients scale, the normalized descriptor does not (up to 8-bit rounding).
    mean = p.mean(axis=(1, 2), keepdims=True)
    contrast = np.clip(np.rint(mean + 1.3 * (p - mean)), 0, 255).astype(np.uint8)
    cos = (describe(contrast, "psift") * base).sum(axis=1)
    assert cos.min() > 0.99, cos
    # Upright, not rotation invariant: a 90° rotation moves the votes by two orientation bins.
    rotated = describe(np.rot90(p.astype(np.uint8), k=1, axes=(1, 2)).copy(), "psift")
    assert ((rotated * base).sum(axis=1)).max() < 0.9
    # Mirror symmetry of a centred grid (psift-m3; psift's keypoint is pixel 31, half a pixel
    # off the centre, as in the paper's code): flipping left-right mirrors cells and orientations.
    m3 = describe(p.astype(np.uint8), "psift-m3")
    flipped = describe(p[:, :, ::-1].astype(np.uint8).copy(), "psift-m3").reshape(4, 8, 8, 8)
    mirrored = m3.reshape(4, 8, 8, 8)[:, :, ::-1, :][..., (4 - np.arange(8)) % 8]
    assert np.abs(flipped - mirrored).max() < 1e-4


def test_bad_input_is_an_error():
    with pytest.raises(porepatch.InputError):
        describe(np.zeros((2, 32, 32), np.uint8), "psift")
    with pytest.raises(porepatch.Error, match="descriptor"):
        describe(np.zeros((2, 64, 64), np.uint8), "surf")
    assert describe(np.zeros((0, 64, 64), np.uint8), "sift").shape == (0, 128)
    # A constant patch has no gradient: the zero vector, never NaN.
    assert not describe(np.full((1, 64, 64), 90, np.uint8), "psift").any()
