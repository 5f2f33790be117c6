/* vkd fast renderer: whole CartPole/Acrobot scenes with SDL_gfx's polygon fill, anti-aliased lines
 * and circles, and a sparse INTER_AREA downsample of what the shapes changed. Same rules as
 * render.py's numpy primitives, which stay the readable reference and the fallback.
 * Built on first use by vkd_env/raster.py. */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <math.h>
#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif

/* ------------------------------------------------------------------------------------------
 * Whole scenes. A canvas holds the full-resolution gray image in pygame's coordinates (before
 * its vertical flip), equal to the background between frames; drawing records the dirty
 * extent of every row, the sparse INTER_AREA reads only those spans and restores them. */
typedef struct {
    int w, h;
    double *img;           /* h*w, equal to bg outside a frame */
    const double *bg;      /* h*w, pygame coordinates */
    int *dmin, *dmax;      /* dirty [dmin, dmax] per row */
    const int *cj, *ri;    /* INTER_AREA tables (image rows, i.e. after the flip) */
    const double *cw, *rw;
    const double *bg_out;  /* 84*84 background frame, unrounded */
    double norm;
    double acc[85 * 85];
} canvas;

void *vkd_canvas_new(int w, int h, const double *bg, const int *cj, const double *cw,
                     const int *ri, const double *rw, const double *bg_out, double norm) {
    canvas *c = (canvas *)calloc(1, sizeof(canvas));
    c->w = w; c->h = h; c->bg = bg; c->cj = cj; c->cw = cw; c->ri = ri; c->rw = rw;
    c->bg_out = bg_out; c->norm = norm;
    c->img = (double *)malloc(sizeof(double) * w * h);
    memcpy(c->img, bg, sizeof(double) * w * h);
    c->dmin = (int *)malloc(sizeof(int) * h);
    c->dmax = (int *)malloc(sizeof(int) * h);
    for (int y = 0; y < h; y++) { c->dmin[y] = w; c->dmax[y] = -1; }
    return c;
}

void vkd_canvas_free(void *p) {
    canvas *c = (canvas *)p;
    if (!c) return;
    free(c->img); free(c->dmin); free(c->dmax); free(c);
}

static inline void mark(canvas *c, int y, int a, int b) {
    if (a < c->dmin[y]) c->dmin[y] = a;
    if (b > c->dmax[y]) c->dmax[y] = b;
}

static inline void c_put(canvas *c, int x, int y, double v) {
    if (x < 0 || x >= c->w || y < 0 || y >= c->h) return;
    c->img[(long)y * c->w + x] = v; mark(c, y, x, x);
}

static inline void c_blend(canvas *c, int x, int y, double v, int weight) {
    if (x < 0 || x >= c->w || y < 0 || y >= c->h) return;
    double alpha = (double)((255 * weight) >> 8) / 256.0;
    double *p = c->img + (long)y * c->w + x;
    *p += (v - *p) * alpha; mark(c, y, x, x);
}

static void c_fill(canvas *c, const int *vx, const int *vy, int n, double v) {
    int miny = vy[0], maxy = vy[0];
    for (int i = 1; i < n; i++) { if (vy[i] < miny) miny = vy[i]; if (vy[i] > maxy) maxy = vy[i]; }
    int64_t ints[16];
    for (int y = miny; y <= maxy; y++) {
        int k = 0;
        for (int i = 0; i < n; i++) {
            int a = i == 0 ? n - 1 : i - 1, b = i == 0 ? 0 : i;
            int y1 = vy[a], y2 = vy[b], x1, x2;
            if (y1 < y2) { x1 = vx[a]; x2 = vx[b]; }
            else if (y1 > y2) { y2 = vy[a]; y1 = vy[b]; x2 = vx[a]; x1 = vx[b]; }
            else continue;
            if ((y >= y1 && y < y2) || (y == maxy && y > y1 && y <= y2)) {
                int64_t q = ((int64_t)65536 * (y - y1)) / (y2 - y1);
                ints[k++] = q * (x2 - x1) + (int64_t)65536 * x1;
            }
        }
        for (int i = 1; i < k; i++) {
            int64_t t = ints[i]; int j = i - 1;
            while (j >= 0 && ints[j] > t) { ints[j + 1] = ints[j]; j--; }
            ints[j + 1] = t;
        }
        if (y < 0 || y >= c->h) continue;
        for (int i = 0; i + 1 < k; i += 2) {
            int64_t xa = ints[i] + 1, xb = ints[i + 1] - 1;
            int a = (int)((xa >> 16) + ((xa & 32768) >> 15));
            int b = (int)((xb >> 16) + ((xb & 32768) >> 15));
            if (a < 0) a = 0;
            if (b > c->w - 1) b = c->w - 1;
            if (a > b) continue;
            double *p = c->img + (long)y * c->w;
            for (int x = a; x <= b; x++) p[x] = v;
            mark(c, y, a, b);
        }
    }
}

static void c_aaline(canvas *c, int x1, int y1, int x2, int y2, double v) {
    int xx0 = x1, yy0 = y1, xx1 = x2, yy1 = y2;
    if (yy0 > yy1) { int t = yy0; yy0 = yy1; yy1 = t; t = xx0; xx0 = xx1; xx1 = t; }
    int dx = xx1 - xx0, dy = yy1 - yy0, xdir = 1;
    if (dx < 0) { xdir = -1; dx = -dx; }
    if (dx == 0) {
        if (dy > 0) for (int y = yy0; y <= yy0 + dy; y++) c_put(c, x1, y, v);
        else c_put(c, x1, y1, v);
        return;
    }
    if (dy == 0) {
        int a = xx0, b = xx0 + xdir * dx;
        if (a > b) { int t = a; a = b; b = t; }
        for (int x = a; x <= b; x++) c_put(c, x, y1, v);
        return;
    }
    c_blend(c, x1, y1, v, 256);
    uint32_t erracc = 0, erracctmp, erradj, wgt;
    if (dy > dx) {
        erradj = (uint32_t)(((uint32_t)(dx << 16) / (uint32_t)dy) << 16);
        int x0pxdir = xx0 + xdir;
        while (--dy) {
            erracctmp = erracc; erracc += erradj;
            if (erracc <= erracctmp) { xx0 = x0pxdir; x0pxdir += xdir; }
            yy0++;
            wgt = (erracc >> 24) & 255;
            c_blend(c, xx0, yy0, v, 255 - (int)wgt);
            c_blend(c, x0pxdir, yy0, v, (int)wgt);
        }
    } else {
        erradj = (uint32_t)(((uint32_t)(dy << 16) / (uint32_t)dx) << 16);
        int y0p1 = yy0 + 1;
        while (--dx) {
            erracctmp = erracc; erracc += erradj;
            if (erracc <= erracctmp) { yy0 = y0p1; y0p1++; }
            xx0 += xdir;
            wgt = (erracc >> 24) & 255;
            c_blend(c, xx0, yy0, v, 255 - (int)wgt);
            c_blend(c, xx0, y0p1, v, (int)wgt);
        }
    }
}

static void c_polygon(canvas *c, const int *vx, const int *vy, int n, double v) {
    for (int i = 0; i < n; i++) { int j = (i + 1) % n; c_aaline(c, vx[i], vy[i], vx[j], vy[j], v); }
    c_fill(c, vx, vy, n, v);
}

/* A precomputed circle: alpha on a (2r+3)^2 grid centred at (r+1, r+1). */
static void c_sprite(canvas *c, const double *alpha, int r, int cx, int cy, double v) {
    int size = 2 * r + 3;
    for (int j = 0; j < size; j++) {
        int y = cy - (r + 1) + j;
        if (y < 0 || y >= c->h) continue;
        for (int i = 0; i < size; i++) {
            double a = alpha[j * size + i];
            if (a == 0.0) continue;
            int x = cx - (r + 1) + i;
            if (x < 0 || x >= c->w) continue;
            double *p = c->img + (long)y * c->w + x;
            *p += (v - *p) * a; mark(c, y, x, x);
        }
    }
}

/* Sparse INTER_AREA of the dirty spans (flipped: image row = h-1-y), restore, write uint8. */
static void c_emit(canvas *c, uint8_t *out) {
    const int ow = 85;
    memset(c->acc, 0, sizeof(c->acc));
    for (int y = 0; y < c->h; y++) {
        if (c->dmax[y] < c->dmin[y]) continue;
        int yi = c->h - 1 - y, i = c->ri[yi];
        double wy0 = c->rw[yi], wy1 = 1.0 - wy0;
        double *p = c->img + (long)y * c->w;
        const double *q = c->bg + (long)y * c->w;
        for (int x = c->dmin[y]; x <= c->dmax[y]; x++) {
            double d = p[x] - q[x];
            if (d == 0.0) continue;
            p[x] = q[x];
            int j = c->cj[x];
            double wx0 = c->cw[x], wx1 = 1.0 - wx0;
            double *o = c->acc + i * ow + j;
            o[0] += d * wy0 * wx0;
            if (wx1 > 0) o[1] += d * wy0 * wx1;
            if (wy1 > 0) { o[ow] += d * wy1 * wx0; if (wx1 > 0) o[ow + 1] += d * wy1 * wx1; }
        }
        c->dmin[y] = c->w; c->dmax[y] = -1;
    }
    for (int i = 0; i < 84; i++)
        for (int j = 0; j < 84; j++) {
            double v = nearbyint(c->bg_out[i * 84 + j] + c->acc[i * ow + j] / c->norm);
            out[i * 84 + j] = (uint8_t)(v < 0 ? 0 : (v > 255 ? 255 : v));
        }
}

/* gymnasium CartPole-v1's render (600x400), for n states [x, x_dot, theta, theta_dot]. */
void vkd_cartpole(void *p, const double *states, int n, int stride, const double *axle, int axle_r,
                  double cart_v, double pole_v, double axle_v, uint8_t *out) {
    canvas *c = (canvas *)p;
    const double scale = c->w / (2.4 * 2), polelen = scale * (2 * 0.5);
    for (int k = 0; k < n; k++) {
        const double *s = states + (long)k * stride;
        double cartx = s[0] * scale + c->w / 2.0, carty = 100, a = -s[2];
        int vx[4], vy[4];
        const double cl[4][2] = {{-25, -15}, {-25, 15}, {25, 15}, {25, -15}};
        for (int i = 0; i < 4; i++) { vx[i] = (int)(cl[i][0] + cartx); vy[i] = (int)(cl[i][1] + carty); }
        c_polygon(c, vx, vy, 4, cart_v);
        const double pl[4][2] = {{-5, -5}, {-5, polelen - 5}, {5, polelen - 5}, {5, -5}};
        double ca = cos(a), sa = sin(a);
        for (int i = 0; i < 4; i++) {
            double px = pl[i][0], py = pl[i][1];
            vx[i] = (int)(px * ca - py * sa + cartx);
            vy[i] = (int)(px * sa + py * ca + carty + 7.5);
        }
        c_polygon(c, vx, vy, 4, pole_v);
        c_sprite(c, axle, axle_r, (int)cartx, (int)(carty + 7.5), axle_v);
        int y = 100; /* the track line is drawn last, over everything */
        for (int x = c->dmin[y]; x <= c->dmax[y]; x++) c->img[(long)y * c->w + x] = 0.0;
        c_emit(c, out + (long)k * 84 * 84);
    }
}

/* gymnasium Acrobot-v1's render (500x500), for n states [theta1, theta2, ...]. */
void vkd_acrobot(void *p, const double *states, int n, int stride, const double *joint, int joint_r,
                 double link_v, double joint_v, uint8_t *out) {
    canvas *c = (canvas *)p;
    const double scale = c->w / (2.2 * 2), off = c->w / 2.0, llen = scale;
    for (int k = 0; k < n; k++) {
        const double *s = states + (long)k * stride;
        double ox[2] = {0.0, sin(s[0]) * scale}, oy[2] = {0.0, -cos(s[0]) * scale};
        double th[2] = {s[0] - M_PI / 2, s[0] + s[1] - M_PI / 2};
        const double ll[4][2] = {{0, -0.1 * scale}, {0, 0.1 * scale}, {llen, 0.1 * scale}, {llen, -0.1 * scale}};
        for (int m = 0; m < 2; m++) {
            double x = ox[m] + off, y = oy[m] + off, ct = cos(th[m]), st = sin(th[m]);
            int vx[4], vy[4];
            for (int i = 0; i < 4; i++) {
                vx[i] = (int)(ll[i][0] * ct - ll[i][1] * st + x);
                vy[i] = (int)(ll[i][0] * st + ll[i][1] * ct + y);
            }
            c_polygon(c, vx, vy, 4, link_v);
            c_sprite(c, joint, joint_r, (int)x, (int)y, joint_v);
        }
        c_emit(c, out + (long)k * 84 * 84);
    }
}
