"""The 3D-aware scale on the white-light frame (issue 17): the tick step follows the image scale,
the labels are outlined and clear of the line, each size is printed once with the digits its
uncertainty supports."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from endo3d.measure.overlay import OUTLINE_RGB, SCALE_RGB, ScaleOptions, draw_scale, scale_primitives
from endo3d.measure.profile import line_profile
from endo3d.measure.ruler import find_polyp, format_length, measure
from ruler_rig import MODEL, line_on


def _profile_on(surface_fn, n=480, sigma_px=0.05):
    uv, _ = line_on(surface_fn, n)
    return line_profile(uv, np.full(n, sigma_px), np.ones(n), np.zeros(n, int), MODEL, corr_rows=3.0)


def _cap(X, a=4.0, h=2.4):
    rho = (a * a + h * h) / (2 * h)
    r2 = X[:, 0] ** 2 + X[:, 1] ** 2
    cap = 30.0 - (np.sqrt(np.clip(rho ** 2 - r2, 0, None)) - (rho - h))
    return np.minimum(30.0, np.where(r2 < a * a, cap, 30.0))


def _ticks(ops) -> list[np.ndarray]:
    """Centres (px) of the scale's tick marks among the drawing calls."""
    out = []
    for fn, args, kw in ops:
        if fn is cv2.line and args[2] == SCALE_RGB and kw.get("shift") == 4:
            out.append((np.array(args[0]) + np.array(args[1])) / 32.0)
    return out


def _texts(ops, colour=None) -> list[tuple[str, tuple[int, int], float, int]]:
    return [(a[0], a[1], a[3], a[5]) for fn, a, kw in ops if fn is cv2.putText and (colour is None or a[4] == colour)]


@pytest.mark.parametrize("shrink, step", [(1.0, 1.0), (0.3, 2.0), (0.1, 5.0), (0.06, 10.0)])
def test_the_tick_step_follows_the_image_scale(shrink, step):
    """The same wall seen smaller on the image (fewer pixels per mm): 1, 2, 5 then 10 mm ticks, at
    least 6 px apart wherever the line goes."""
    prof = _profile_on(lambda X: 30.0 + 0.3 * X[:, 1])
    prof = replace(prof, uv=prof.uv * shrink)  # the same 3D profile, drawn smaller
    ops = scale_primitives((480, 640), prof)
    ticks = np.array(_ticks(ops))
    gaps = np.linalg.norm(np.diff(ticks, axis=0), axis=1)
    assert np.quantile(gaps, 0.05) >= 6.0
    # the step is the smallest that keeps them apart: 3D distance between ticks
    pts = MODEL.triangulate(ticks / shrink)
    np.testing.assert_allclose(np.median(np.linalg.norm(np.diff(pts, axis=0), axis=1)), step, rtol=0.02)


def test_labels_are_outlined_clear_of_the_line_and_the_size_is_printed_once():
    prof = _profile_on(_cap, n=900)
    p = find_polyp(prof)
    assert p.found
    ops = scale_primitives((480, 640), prof, p.as_measurement(), p)
    number = format_length(p.size_mm, p.uncertainty_mm).split(" ±")[0]
    # the polyp's size once: the measurement between its own base points is not printed again
    assert sum(number in t[0] for t in _texts(ops)) == 2  # its outline and its colour
    assert "+/-" not in " ".join(t[0] for t in _texts(ops))
    # every text has its outline (drawn first, thicker, near black, never black)
    outl = _texts(ops, OUTLINE_RGB)
    assert len(outl) == len(_texts(ops)) - len(outl) and all(np.array(OUTLINE_RGB) > 0)
    # no label box touches the line
    line = prof.uv[prof.valid]
    for txt, (x, y), fs, th in _texts(ops, SCALE_RGB) + _texts(ops, (90, 200, 255)):
        (w, h), base = cv2.getTextSize(txt, cv2.FONT_HERSHEY_SIMPLEX, fs, th)
        inside = (line[:, 0] > x - 1) & (line[:, 0] < x + w + 1) & (line[:, 1] > y - h - 1) & (line[:, 1] < y + base)
        assert not inside.any(), txt


def test_a_measurement_prints_its_digits_and_the_surface_length_only_when_it_differs():
    flat = _profile_on(lambda X: np.full(len(X), 30.0))
    m = measure(flat, flat.uv[60], flat.uv[400])
    texts = " ".join(t[0] for t in _texts(scale_primitives((480, 640), flat, m)))
    d, s = format_length(m.distance_mm, m.uncertainty_mm).split(" ± ")
    assert d in texts and s in texts and "surface" not in texts  # on a flat wall they agree
    bump = _profile_on(lambda X: 30.0 - 1.5 * np.exp(-0.5 * (X[:, 1] / 1.2) ** 2), n=900)
    k = int(np.argmin(bump.points[:, 2]))
    mb = measure(bump, bump.uv[k - 120], bump.uv[k + 120])
    texts = " ".join(t[0] for t in _texts(scale_primitives((480, 640), bump, mb)))
    assert "surface" in texts and format_length(mb.along_surface_mm, mb.along_uncertainty_mm).split(" ±")[0] in texts
    refused = measure(flat, flat.uv[100], flat.uv[100])
    img = draw_scale(np.full((480, 640, 3), 255, np.uint8), flat, refused)
    assert img.shape == (480, 640, 3) and (img < 100).any()  # outlined text shows on white


def test_scale_options_are_checked():
    with pytest.raises(ValueError, match="steps_mm"):
        ScaleOptions(steps_mm=(2.0, 1.0))
    with pytest.raises(ValueError, match="min_tick_px"):
        ScaleOptions(min_tick_px=0.0)
