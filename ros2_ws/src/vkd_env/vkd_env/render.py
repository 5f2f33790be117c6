"""Frames for the pixel environments: gymnasium's reference render and a fast faithful redraw.

A frame is what gymnasium's own ``rgb_array`` render of the ``CartPole-v1`` (600x400) or
``Acrobot-v1`` (500x500) state gives after RGB->gray (``cv2.COLOR_RGB2GRAY``) and
``cv2.resize(..., (84, 84), interpolation=cv2.INTER_AREA)``: uint8 [84, 84].

The fast renderer (:class:`FastRenderer`) draws the same scene without pygame, in gray,
at full resolution and only inside the resize blocks the shapes touch:

* polygons are filled with the scanline rule of SDL_gfx's ``filledPolygon`` (the code
  behind ``pygame.gfxdraw.filled_polygon``) on integer-truncated vertices, so fills match
  pixel for pixel;
* the anti-aliased outlines (``gfxdraw.aapolygon``) are drawn with the same Wu
  error-accumulator lines SDL_gfx uses, blended into the gray image;
* circles (the axle, the acrobot joints) use the midpoint rules of SDL_gfx's
  ``filledCircle`` and the weights of its ``aaellipse``, precomputed once per radius;
* 600/84 = 50/7 and 400/84 = 100/21 (500/84 = 125/21): INTER_AREA's weights repeat every
  50 (100, 125) input pixels, so resizing just the touched blocks and pasting them over a
  pre-resized background gives exactly the full-frame result.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass

import cv2
import numpy as np

# imported with this module, not on first use: raster reads the C source at its import, so the C a
# process compiles always matches the Python it started with (a lazy import could read a newer file)
from vkd_env import raster

FRAME = 84
WHITE = 255.0


def gray_of(rgb: tuple[int, int, int]) -> float:
    """cv2's RGB->gray weights (ITU-R 601), unrounded."""
    r, g, b = rgb
    return 0.299 * r + 0.587 * g + 0.114 * b


def to_frame(rgb: np.ndarray) -> np.ndarray:
    """The reference preprocessing: RGB uint8 [H, W, 3] -> gray -> INTER_AREA 84x84 (the default
    observation contract, :mod:`vkd_env.contract`)."""
    from vkd_env.contract import DEFAULT

    return DEFAULT.frame(rgb, "rgb8")


# ----------------------------------------------------------------------------- primitives
def fill_polygon(img: np.ndarray, vx: np.ndarray, vy: np.ndarray, value: float, ox: int = 0, oy: int = 0) -> None:
    """SDL_gfx ``filledPolygon`` on integer vertices, written into ``img`` offset by (ox, oy).

    For each scanline y in [miny, maxy] every non-horizontal edge with y1 <= y < y2 (or the
    last line) contributes ``((65536*(y-y1)) // (y2-y1)) * (x2-x1) + 65536*x1`` (C division,
    truncating to zero); sorted pairs give spans [round(a+1), round(b-1)] in 16.16 fixed point.
    """
    n = len(vx)
    miny, maxy = int(vy.min()), int(vy.max())
    ys = np.arange(miny, maxy + 1, dtype=np.int64)
    ints = []
    for i in range(n):
        a, b = (n - 1, 0) if i == 0 else (i - 1, i)
        y1, y2, x1, x2 = int(vy[a]), int(vy[b]), int(vx[a]), int(vx[b])
        if y1 == y2:
            continue
        if y1 > y2:
            y1, y2, x1, x2 = y2, y1, x2, x1
        take = ((ys >= y1) & (ys < y2)) | ((ys == maxy) & (ys > y1) & (ys <= y2))
        num = 65536 * (ys - y1)
        q = np.sign(num) * (np.abs(num) // (y2 - y1))  # C truncation
        ints.append(np.where(take, q * (x2 - x1) + 65536 * x1, np.iinfo(np.int64).max))
    if not ints:
        return
    vals = np.sort(np.stack(ints, axis=1), axis=1)
    # our polygons are convex: at most two crossings per scanline
    a, b = vals[:, 0], vals[:, 1]
    ok = b != np.iinfo(np.int64).max
    xa = a + 1
    xa = (xa >> 16) + ((xa & 32768) >> 15)
    xb = b - 1
    xb = (xb >> 16) + ((xb & 32768) >> 15)
    ok &= xb >= xa
    if not ok.any():
        return
    ys, xa, xb = ys[ok] - oy, xa[ok] - ox, xb[ok] - ox
    h, w = img.shape
    keep = (ys >= 0) & (ys < h)
    ys, xa, xb = ys[keep], np.clip(xa[keep], 0, w), np.clip(xb[keep], -1, w - 1)
    if len(ys) == 0:
        return
    y0 = ys[0]
    cols = np.arange(w)
    mask = (cols[None, :] >= xa[:, None]) & (cols[None, :] <= xb[:, None])
    block = img[y0:y0 + len(ys)]
    block[mask] = value


def _blend(img: np.ndarray, xs: np.ndarray, ys: np.ndarray, value: float, weight: np.ndarray) -> None:
    """SDL_gfx ``pixelColorWeight``: alpha = (255*w) >> 8, dst += (src - dst) * alpha / 256."""
    h, w = img.shape
    keep = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
    xs, ys, alpha = xs[keep], ys[keep], ((255 * weight[keep]) >> 8) / 256.0
    # sequential semantics for repeated pixels are not needed: within one line no pixel repeats
    img[ys, xs] += (value - img[ys, xs]) * alpha


def aa_line(img: np.ndarray, x1: int, y1: int, x2: int, y2: int, value: float, ox: int = 0, oy: int = 0) -> None:
    """SDL_gfx ``_aalineRGBA`` without the end point (what ``aapolygon`` draws per edge)."""
    x1, y1, x2, y2 = x1 - ox, y1 - oy, x2 - ox, y2 - oy
    h, w = img.shape
    xx0, yy0, xx1, yy1 = x1, y1, x2, y2
    if yy0 > yy1:
        xx0, yy0, xx1, yy1 = xx1, yy1, xx0, yy0
    dx, dy = xx1 - xx0, yy1 - yy0
    xdir = 1 if dx >= 0 else -1
    dx = abs(dx)
    if dx == 0:  # vertical: yy0 .. yy0+dy (draw_endpoint=0 still draws the span when dy > 0)
        if dy > 0:
            if 0 <= x1 < w:
                lo, hi = max(yy0, 0), min(yy0 + dy, h - 1)
                if lo <= hi:
                    img[lo:hi + 1, x1] = value
        elif 0 <= x1 < w and 0 <= y1 < h:
            img[y1, x1] = value
        return
    if dy == 0:  # horizontal: xx0 .. xx0 + xdir*dx
        if 0 <= y1 < h:
            a, b = sorted((xx0, xx0 + xdir * dx))
            a, b = max(a, 0), min(b, w - 1)
            if a <= b:
                img[y1, a:b + 1] = value
        return
    if 0 <= x1 < w and 0 <= y1 < h:  # the initial pixel, in the plain colour
        img[y1, x1] += (value - img[y1, x1]) * (255 / 256.0)
    if dy > dx:  # y-major
        erradj = ((dx << 16) // dy) << 16
        k = np.arange(1, dy, dtype=np.uint64)
        acc = k * np.uint64(erradj)
        adv = (acc >> np.uint64(32)).astype(np.int64)
        wgt = ((acc >> np.uint64(24)) & np.uint64(255)).astype(np.int64)
        xs = xx0 + xdir * adv
        ys = yy0 + k.astype(np.int64)
        _blend(img, xs, ys, value, 255 - wgt)
        _blend(img, xs + xdir, ys, value, wgt)
    else:  # x-major
        erradj = ((dy << 16) // dx) << 16
        k = np.arange(1, dx, dtype=np.uint64)
        acc = k * np.uint64(erradj)
        adv = (acc >> np.uint64(32)).astype(np.int64)
        wgt = ((acc >> np.uint64(24)) & np.uint64(255)).astype(np.int64)
        xs = xx0 + xdir * k.astype(np.int64)
        ys = yy0 + adv
        _blend(img, xs, ys, value, 255 - wgt)
        _blend(img, xs, ys + 1, value, wgt)


def aa_polygon(img, vx, vy, value, ox=0, oy=0) -> None:
    n = len(vx)
    for i in range(n):
        j = (i + 1) % n
        aa_line(img, int(vx[i]), int(vy[i]), int(vx[j]), int(vy[j]), value, ox, oy)


@dataclass(frozen=True)
class CircleSprite:
    """A filled + anti-aliased circle of one radius: coverage weights on a (2r+3)^2 grid."""

    radius: int
    alpha: np.ndarray  # float [2r+3, 2r+3] in [0, 1]; 1 = fully the circle's colour

    @staticmethod
    def make(radius: int) -> "CircleSprite":
        size = 2 * radius + 3
        img = np.zeros((size, size), dtype=np.float64)  # 0 = background, 1 = colour
        c = radius + 1
        _aa_ellipse(img, c, c, radius, radius)
        _filled_circle(img, c, c, radius)
        return CircleSprite(radius, img)

    def draw(self, img: np.ndarray, cx: int, cy: int, value: float, ox: int = 0, oy: int = 0) -> None:
        r = self.radius + 1
        x0, y0 = cx - r - ox, cy - r - oy
        h, w = img.shape
        a = self.alpha
        xs0, ys0 = max(x0, 0), max(y0, 0)
        xs1, ys1 = min(x0 + a.shape[1], w), min(y0 + a.shape[0], h)
        if xs0 >= xs1 or ys0 >= ys1:
            return
        sub = a[ys0 - y0:ys1 - y0, xs0 - x0:xs1 - x0]
        region = img[ys0:ys1, xs0:xs1]
        region += (value - region) * sub


def _filled_circle(img: np.ndarray, x: int, y: int, rad: int) -> None:
    """SDL_gfx ``filledCircleRGBA`` (midpoint, horizontal spans), painting coverage 1."""
    cx, cy, df, d_e, d_se = 0, rad, 1 - rad, 3, -2 * rad + 5
    ocx, ocy = 0xFFFF, 0xFFFF
    while True:
        xpcx, xmcx, xpcy, xmcy = x + cx, x - cx, x + cy, x - cy
        if ocy != cy:
            if cy > 0:
                img[y + cy, xmcx:xpcx + 1] = 1.0
                img[y - cy, xmcx:xpcx + 1] = 1.0
            else:
                img[y, xmcx:xpcx + 1] = 1.0
            ocy = cy
        if ocx != cx:
            if cx != cy:
                if cx > 0:
                    img[y - cx, xmcy:xpcy + 1] = 1.0
                    img[y + cx, xmcy:xpcy + 1] = 1.0
                else:
                    img[y, xmcy:xpcy + 1] = 1.0
            ocx = cx
        if df < 0:
            df += d_e
            d_e += 2
            d_se += 2
        else:
            df += d_se
            d_e += 2
            d_se += 4
            cy -= 1
        cx += 1
        if cx > cy:
            break


def _aa_ellipse(img: np.ndarray, x: int, y: int, rx: int, ry: int) -> None:
    """SDL_gfx ``aaellipseRGBA`` (what ``aacircle`` draws), blending coverage into ``img``."""

    def put(px, py, weight):
        alpha = ((255 * weight) >> 8) / 256.0
        img[py, px] += (1.0 - img[py, px]) * alpha

    def put_full(px, py):
        img[py, px] += (1.0 - img[py, px]) * (255 / 256.0)

    a2, b2 = rx * rx, ry * ry
    ds, dt = 2 * a2, 2 * b2
    xc2, yc2 = 2 * x, 2 * y
    sab = math.sqrt(a2 + b2)
    od = int(round(sab * 0.01)) + 1
    dxt = int(round(a2 / sab)) + od
    t, s, d = 0, -2 * a2 * ry, 0
    xp, yp = x, y - ry
    put_full(xp, yp)
    put_full(xc2 - xp, yp)
    put_full(xp, yc2 - yp)
    put_full(xc2 - xp, yc2 - yp)
    for _ in range(1, dxt + 1):
        xp -= 1
        d += t - b2
        if d >= 0:
            ys = yp - 1
        elif (d - s - a2) > 0:
            if (2 * d - s - a2) >= 0:
                ys = yp + 1
            else:
                ys = yp
                yp += 1
                d -= s + a2
                s += ds
        else:
            yp += 1
            ys = yp + 1
            d -= s + a2
            s += ds
        t -= dt
        if s != 0:
            cp = abs(d) / abs(s)
            if cp > 1.0:
                cp = 1.0
        else:
            cp = 1.0
        weight = int(cp * 255)
        iweight = 255 - weight
        xx = xc2 - xp
        put(xp, yp, iweight)
        put(xx, yp, iweight)
        put(xp, ys, weight)
        put(xx, ys, weight)
        yy = yc2 - yp
        put(xp, yy, iweight)
        put(xx, yy, iweight)
        yy = yc2 - ys
        put(xp, yy, weight)
        put(xx, yy, weight)
    dyt = int(round(b2 / sab)) + od
    for _ in range(1, dyt + 1):
        yp += 1
        d -= s + a2
        if d <= 0:
            xs = xp + 1
        elif (d + t - b2) < 0:
            if (2 * d + t - b2) <= 0:
                xs = xp - 1
            else:
                xs = xp
                xp -= 1
                d += t - b2
                t -= dt
        else:
            xp -= 1
            xs = xp - 1
            d += t - b2
            t -= dt
        s += ds
        if t != 0:
            cp = abs(d) / abs(t)
            if cp > 1.0:
                cp = 1.0
        else:
            cp = 1.0
        weight = int(cp * 255)
        iweight = 255 - weight
        xx = xc2 - xp
        yy = yc2 - yp
        put(xp, yp, iweight)
        put(xx, yp, iweight)
        put(xp, yy, iweight)
        put(xx, yy, iweight)
        xx = xc2 - xs
        put(xs, yp, weight)
        put(xx, yp, weight)
        put(xs, yy, weight)
        put(xx, yy, weight)


class Kernels:
    """Where the compiled C library lives (``_raster.c``: whole scenes, see :class:`_CScene`); the
    numpy scenes below draw with the numpy primitives above, the same rules, as the fallback."""

    def __init__(self, use_c: bool = True):
        self.lib = raster.load() if use_c else None

    @property
    def name(self) -> str:
        return "c" if self.lib is not None else "numpy"

    fill = staticmethod(fill_polygon)
    aa_polygon = staticmethod(aa_polygon)


def _area_table(n_in: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """INTER_AREA weights n_in -> 84: per input pixel its first output index and overlap
    with it (the rest goes to the next output), and the dense [84, n_in] matrix."""
    s = n_in / FRAME
    first = np.empty(n_in, np.int32)
    frac = np.empty(n_in, np.float64)
    dense = np.zeros((FRAME, n_in))
    for x in range(n_in):
        j = int(math.floor(x / s))
        edge = (j + 1) * s
        a = min(1.0, edge - x)
        first[x], frac[x] = j, a
        dense[j, x] += a / s
        if a < 1.0 and j + 1 < FRAME:
            dense[j + 1, x] += (1.0 - a) / s
    return first, frac, dense


# ----------------------------------------------------------------------------- scenes
class _BlockResizer:
    """INTER_AREA to 84x84 done block-wise: only the touched blocks are resized and pasted."""

    def __init__(self, width: int, height: int, background: np.ndarray):
        self.w, self.h = width, height
        self.cj, self.cw, wx = _area_table(width)
        self.ri, self.rw, wy = _area_table(height)
        self.norm = (width / FRAME) * (height / FRAME)
        self.bg_float = wy @ background @ wx.T  # the background's INTER_AREA, unrounded
        gx, gy = math.gcd(width, FRAME), math.gcd(height, FRAME)
        self.bx_in, self.bx_out = width // gx, FRAME // gx  # e.g. 50 px -> 7 px
        self.by_in, self.by_out = height // gy, FRAME // gy
        self.background = background  # float gray [H, W]
        self.bg_frame = cv2.resize(np.clip(np.rint(background), 0, 255).astype(np.uint8),
                                   (FRAME, FRAME), interpolation=cv2.INTER_AREA)

    def window(self, x0: float, x1: float, y0: float, y1: float) -> tuple[int, int, int, int]:
        """Block-aligned pixel window [X0, X1) x [Y0, Y1) covering the box (with a margin)."""
        X0 = max(int(math.floor((x0 - 2) / self.bx_in)), 0) * self.bx_in
        X1 = min(int(math.floor((x1 + 2) / self.bx_in)) + 1, self.w // self.bx_in) * self.bx_in
        Y0 = max(int(math.floor((y0 - 2) / self.by_in)), 0) * self.by_in
        Y1 = min(int(math.floor((y1 + 2) / self.by_in)) + 1, self.h // self.by_in) * self.by_in
        return X0, max(X1, X0), Y0, max(Y1, Y0)

    def compose(self, patch: np.ndarray, X0: int, Y0: int, out: np.ndarray | None = None) -> np.ndarray:
        frame = self.bg_frame.copy() if out is None else out
        if out is not None:
            out[...] = self.bg_frame
        if patch.size == 0:
            return frame
        small = cv2.resize(np.clip(np.rint(patch), 0, 255).astype(np.uint8),
                           (patch.shape[1] * self.bx_out // self.bx_in, patch.shape[0] * self.by_out // self.by_in),
                           interpolation=cv2.INTER_AREA)
        fx, fy = X0 * self.bx_out // self.bx_in, Y0 * self.by_out // self.by_in
        frame[fy:fy + small.shape[0], fx:fx + small.shape[1]] = small
        return frame


class CartPoleScene:
    """Gymnasium CartPole-v1's render, redrawn in gray (600x400, y flipped like pygame)."""

    W, H = 600, 400
    CART = gray_of((0, 0, 0))
    POLE = gray_of((202, 152, 101))
    AXLE = gray_of((129, 132, 203))

    def __init__(self, kernels: Kernels) -> None:
        self.k = kernels
        self.scale = self.W / (2.4 * 2)
        self.polelen = self.scale * (2 * 0.5)
        bg = np.full((self.H, self.W), WHITE)
        bg[self.H - 1 - 100, :] = 0.0  # gfxdraw.hline(0, W, carty=100), after the flip
        self.resizer = _BlockResizer(self.W, self.H, bg)
        self.axle = CircleSprite.make(5)

    def frame(self, state) -> np.ndarray:
        x, theta = float(state[0]), float(state[2])
        cartx = x * self.scale + self.W / 2.0
        carty = 100
        # pygame coordinates (y up before the flip); polygons are truncated to ints like gfxdraw
        cart = [(-25.0 + cartx, -15.0 + carty), (-25.0 + cartx, 15.0 + carty),
                (25.0 + cartx, 15.0 + carty), (25.0 + cartx, -15.0 + carty)]
        l, r, t, b = -5.0, 5.0, self.polelen - 5.0, -5.0
        c, s = math.cos(-theta), math.sin(-theta)
        pole = [(px * c - py * s + cartx, px * s + py * c + carty + 7.5) for px, py in ((l, b), (l, t), (r, t), (r, b))]
        cvx = np.array([int(p[0]) for p in cart]); cvy = np.array([int(p[1]) for p in cart])
        pvx = np.array([int(p[0]) for p in pole]); pvy = np.array([int(p[1]) for p in pole])
        ax, ay = int(cartx), int(carty + 7.5)
        xs = np.concatenate([cvx, pvx, [ax - 6, ax + 6]])
        ys = np.concatenate([cvy, pvy, [ay - 6, ay + 6]])
        # window in flipped (image) rows: row = H-1-y
        X0, X1, Y0, Y1 = self.resizer.window(xs.min(), xs.max(), self.H - 1 - ys.max(), self.H - 1 - ys.min())
        # draw unflipped into a patch covering pygame rows [H-Y1, H-Y0), then flip it
        oy = self.H - Y1
        patch = self.resizer.background[Y0:Y1, X0:X1][::-1].copy()
        self.k.aa_polygon(patch, cvx, cvy, self.CART, X0, oy)
        self.k.fill(patch, cvx, cvy, self.CART, X0, oy)
        self.k.aa_polygon(patch, pvx, pvy, self.POLE, X0, oy)
        self.k.fill(patch, pvx, pvy, self.POLE, X0, oy)
        self.axle.draw(patch, ax, ay, self.AXLE, X0, oy)
        row = 100 - oy
        if 0 <= row < patch.shape[0]:
            patch[row, :] = 0.0
        return self.resizer.compose(patch[::-1], X0, Y0)


class AcrobotScene:
    """Gymnasium Acrobot-v1's render, redrawn in gray (500x500, y flipped like pygame)."""

    W = H = 500
    LINK = gray_of((0, 204, 204))
    JOINT = gray_of((204, 204, 0))

    def __init__(self, kernels: Kernels) -> None:
        self.k = kernels
        self.scale = self.W / (2.2 * 2)
        self.offset = self.W / 2
        bg = np.full((self.H, self.W), WHITE)
        self.line_y = int(1 * self.scale + self.offset)
        bg[self.H - 1 - self.line_y, :] = 0.0  # pygame.draw.line at y = 1*scale + offset
        self.resizer = _BlockResizer(self.W, self.H, bg)
        self.joint = CircleSprite.make(int(0.1 * self.scale))

    def frame(self, state) -> np.ndarray:
        s0, s1 = float(state[0]), float(state[1])
        scale, off = self.scale, self.offset
        p1 = (-1.0 * math.cos(s0) * scale, 1.0 * math.sin(s0) * scale)
        origins = [(0.0, 0.0), (p1[1], p1[0])]  # xys[:, ::-1]
        thetas = [s0 - math.pi / 2, s0 + s1 - math.pi / 2]
        llen = 1.0 * scale
        links = []
        for (ox_, oy_), th in zip(origins, thetas):
            x, y = ox_ + off, oy_ + off
            c, s = math.cos(th), math.sin(th)
            coords = [(px * c - py * s + x, px * s + py * c + y)
                      for px, py in ((0.0, -0.1 * scale), (0.0, 0.1 * scale), (llen, 0.1 * scale), (llen, -0.1 * scale))]
            links.append((np.array([int(p[0]) for p in coords]), np.array([int(p[1]) for p in coords]), int(x), int(y)))
        r = self.joint.radius + 2
        xs = np.concatenate([np.concatenate([vx, [jx - r, jx + r]]) for vx, _, jx, _ in links])
        ys = np.concatenate([np.concatenate([vy, [jy - r, jy + r]]) for _, vy, _, jy in links])
        X0, X1, Y0, Y1 = self.resizer.window(xs.min(), xs.max(), self.H - 1 - ys.max(), self.H - 1 - ys.min())
        oy = self.H - Y1
        patch = self.resizer.background[Y0:Y1, X0:X1][::-1].copy()
        for vx, vy, jx, jy in links:
            self.k.aa_polygon(patch, vx, vy, self.LINK, X0, oy)
            self.k.fill(patch, vx, vy, self.LINK, X0, oy)
            self.joint.draw(patch, jx, jy, self.JOINT, X0, oy)
        return self.resizer.compose(patch[::-1], X0, Y0)


SCENES = {"cartpole": CartPoleScene, "acrobot": AcrobotScene}


class _CScene:
    """A whole scene drawn in C, many states per call; same rules as the numpy scenes. ``raster`` is
    :class:`vkd_env.raster.Raster`, which checks every argument before the C call."""

    # CartPole positions beyond this are far off-screen (the scene is 4.8 m wide): clamped to it, the
    # frame is the same (the empty track) and the kernel's pixel coordinates stay small
    OFF_SCREEN_X = 1e3

    def __init__(self, scene, raster):
        self.scene, self.raster = scene, raster
        r = scene.resizer
        # the C canvas works in pygame coordinates (before the flip)
        self.canvas = raster.canvas(r.w, r.h, np.ascontiguousarray(r.background[::-1]), r.cj, r.cw,
                                    np.ascontiguousarray(r.ri), np.ascontiguousarray(r.rw),
                                    np.ascontiguousarray(r.bg_float), float(r.norm))
        sprite = scene.axle if isinstance(scene, CartPoleScene) else scene.joint
        self.sprite = np.ascontiguousarray(sprite.alpha, dtype=np.float64)
        self.radius = sprite.radius

    def frames(self, states: np.ndarray) -> np.ndarray:
        states = np.ascontiguousarray(states, dtype=np.float64)
        out = np.empty((len(states), FRAME, FRAME), dtype=np.uint8)
        sc = self.scene
        if isinstance(sc, CartPoleScene):
            if states.ndim == 2 and states.shape[1] >= 1 and len(states):
                x = states[:, 0]
                if np.abs(x).max() > self.OFF_SCREEN_X:  # (NaN: left for the check to refuse)
                    states = states.copy()
                    np.clip(x, -self.OFF_SCREEN_X, self.OFF_SCREEN_X, out=states[:, 0])
            self.raster.cartpole(self.canvas, states, self.sprite, self.radius, sc.CART, sc.POLE, sc.AXLE, out)
        else:
            self.raster.acrobot(self.canvas, states, self.sprite, self.radius, sc.LINK, sc.JOINT, out)
        return out


BASE_IDS = {"cartpole": "CartPole-v1", "acrobot": "Acrobot-v1"}


class FastRenderer:
    """Fast faithful frames for one env: ``frame(state)`` and ``frames(states)`` (batched)."""

    def __init__(self, env: str, kernels: str = "auto"):
        if env not in SCENES:
            raise ValueError(f"unknown env {env!r}: expected one of {', '.join(SCENES)}")
        self.env = env
        self.kernels = Kernels(use_c=kernels != "numpy")
        self.scene = SCENES[env](self.kernels)
        self._c = _CScene(self.scene, self.kernels.lib) if self.kernels.lib is not None else None

    def frame(self, state) -> np.ndarray:
        """One frame, uint8 [84, 84]."""
        if self._c is not None:
            return self._c.frames(np.asarray(state, dtype=np.float64)[None])[0]
        return self.scene.frame(state)

    def frames(self, states) -> np.ndarray:
        """Frames for a batch of states [B, D] -> uint8 [B, 84, 84], in one C call."""
        states = np.asarray(states, dtype=np.float64)
        states = states.reshape(len(states), int(np.prod(states.shape[1:])))  # (also for no states)
        if self._c is not None:
            return self._c.frames(states)
        out = np.empty((len(states), FRAME, FRAME), dtype=np.uint8)
        for i, s in enumerate(states):
            out[i] = self.scene.frame(s)
        return out


class ReferenceRenderer:
    """Gymnasium's own pygame render of the state, then the reference preprocessing."""

    def __init__(self, env: str):
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        import gymnasium

        self.env = env
        self.base = gymnasium.make(BASE_IDS[env], render_mode="rgb_array").unwrapped
        self.base.reset(seed=0)

    def frame(self, state) -> np.ndarray:
        self.base.state = np.array(state, dtype=np.float64)
        return to_frame(self.base.render())

    def frames(self, states) -> np.ndarray:
        return np.stack([self.frame(s) for s in states])

    def close(self) -> None:
        self.base.close()


def make_renderer(env: str, renderer: str = "fast"):
    """``renderer="fast"`` (default) or ``"gymnasium"`` (the reference path)."""
    if renderer == "fast":
        return FastRenderer(env)
    if renderer == "gymnasium":
        return ReferenceRenderer(env)
    raise ValueError(f"unknown renderer {renderer!r}: expected 'fast' or 'gymnasium'")
