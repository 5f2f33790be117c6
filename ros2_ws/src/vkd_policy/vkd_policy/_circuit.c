/* The heads' circuit (see fused.py) for a batch, forward and adjoint backward, in C.
 *
 * Same circuit, same identities as the torch path in fused.py: embedding (angle: RY(a_q + w[0,q,0])
 * on |0>, a real product state; amplitude: the normalised real state, then RY(w[0,q,0]) on every
 * wire), the CNOT ring as a permutation, the first layer's RZ as a phase, the second layer's RY
 * (its RZ cancels), <Z_q> with the last ring folded into the signs. Wire 0 is the most significant
 * bit of a basis index.
 *
 * Samples are processed in tiles of TILE, stored amplitude-major (state[k * TILE + t]), so every
 * gate is a loop over TILE consecutive samples that the compiler turns into vector instructions,
 * and a tile's states stay in cache from the embedding to the read-out.
 *
 * The backward pass is the adjoint method: with lambda = sum_q g_q O_q psi (O_q the read-out
 * diagonal), dL/dtheta of a gate RY(theta) is Re(lambda^dagger J psi) with J = [[0, -1], [1, 0]] on
 * its wire, for psi and lambda right after the gate's layer (the gates of a layer commute with J on
 * other wires); lambda is then carried back through the layer's inverse. The forward pass is
 * recomputed per tile instead of stored.
 *
 * Compiled twice from this one file (float: suffix _f, double: suffix _d) by including itself.
 */
#ifndef VKD_REAL

#include <math.h>
#include <stdlib.h>
#include <string.h>

#define TILE 16
#define MAX_QUBITS 12

typedef struct {
    int n, N;
    int perm[1 << MAX_QUBITS];       /* (ring psi)[j] = psi[perm[j]] */
    signed char zimg[MAX_QUBITS][1 << MAX_QUBITS];  /* z_q(image[k]): read-out signs, last ring folded */
    signed char zring[MAX_QUBITS][1 << MAX_QUBITS]; /* z_q(perm[k]): phase signs in ring order */
} tables_t;

static int zsign(int n, int q, int k) { return 1 - 2 * ((k >> (n - 1 - q)) & 1); }

static void make_tables(tables_t *tb, int n) {
    int N = 1 << n, image[1 << MAX_QUBITS];
    tb->n = n;
    tb->N = N;
    for (int k = 0; k < N; k++) {
        int bits[MAX_QUBITS], img = 0;
        for (int q = 0; q < n; q++) bits[q] = (k >> (n - 1 - q)) & 1;
        for (int q = 0; q < n; q++) bits[(q + 1) % n] ^= bits[q];
        for (int q = 0; q < n; q++) img |= bits[q] << (n - 1 - q);
        image[k] = img;
        tb->perm[img] = k;
    }
    for (int q = 0; q < n; q++)
        for (int k = 0; k < N; k++) {
            tb->zimg[q][k] = (signed char)zsign(n, q, image[k]);
            tb->zring[q][k] = (signed char)zsign(n, q, tb->perm[k]);
        }
}

#define VKD_REAL float
#define VKD_SUF(name) name##_f
#include __FILE__
#undef VKD_REAL
#undef VKD_SUF
#define VKD_REAL double
#define VKD_SUF(name) name##_d
#include __FILE__

#else /* ------------------------------------------------------------------ the kernels, per type */

typedef VKD_REAL VKD_SUF(real);
#define R VKD_SUF(real)

/* RY(theta) (c = cos theta/2, s = sin theta/2) on wire q of a real tile */
static void VKD_SUF(ry)(R *restrict a, int n, int q, R c, R s) {
    int stride = 1 << (n - 1 - q), N = 1 << n;
    for (int base = 0; base < N; base += 2 * stride)
        for (int k = base; k < base + stride; k++) {
            R *restrict p0 = a + (size_t)k * TILE, *restrict p1 = a + (size_t)(k + stride) * TILE;
            for (int t = 0; t < TILE; t++) {
                R u = p0[t], v = p1[t];
                p0[t] = c * u - s * v;
                p1[t] = s * u + c * v;
            }
        }
}

/* sum over pairs of wire q of (-l0 * p1 + l1 * p0), per sample (out[t]) */
static void VKD_SUF(ry_grad)(const R *restrict l, const R *restrict p, int n, int q, R *restrict out) {
    int stride = 1 << (n - 1 - q), N = 1 << n;
    for (int base = 0; base < N; base += 2 * stride)
        for (int k = base; k < base + stride; k++) {
            const R *l0 = l + (size_t)k * TILE, *l1 = l + (size_t)(k + stride) * TILE;
            const R *p0 = p + (size_t)k * TILE, *p1 = p + (size_t)(k + stride) * TILE;
            for (int t = 0; t < TILE; t++) out[t] += l1[t] * p0[t] - l0[t] * p1[t];
        }
}

typedef struct {
    R c1[MAX_QUBITS], s1[MAX_QUBITS];  /* first RY layer (amplitude; the angle head's joins its embedding) */
    R c2[MAX_QUBITS], s2[MAX_QUBITS];  /* second RY layer */
    R *cph, *sph;                      /* first RZ layer: cos/sin of the phase, in ring order */
} VKD_SUF(weights_t);

static int VKD_SUF(prepare)(VKD_SUF(weights_t) *wt, const tables_t *tb, const R *w) {
    int n = tb->n, N = tb->N;
    wt->cph = malloc(sizeof(R) * N);
    wt->sph = malloc(sizeof(R) * N);
    if (!wt->cph || !wt->sph) return -1;
    for (int q = 0; q < n; q++) {
        wt->c1[q] = (R)cos(0.5 * w[(0 * n + q) * 2 + 0]);
        wt->s1[q] = (R)sin(0.5 * w[(0 * n + q) * 2 + 0]);
        wt->c2[q] = (R)cos(0.5 * w[(1 * n + q) * 2 + 0]);
        wt->s2[q] = (R)sin(0.5 * w[(1 * n + q) * 2 + 0]);
    }
    for (int k = 0; k < N; k++) {
        double phi = 0.0;
        for (int q = 0; q < n; q++) phi += -0.5 * tb->zring[q][k] * (double)w[(0 * n + q) * 2 + 1];
        wt->cph[k] = (R)cos(phi);
        wt->sph[k] = (R)sin(phi);
    }
    return 0;
}

static void VKD_SUF(release)(VKD_SUF(weights_t) *wt) {
    free(wt->cph);
    free(wt->sph);
}

/* One tile forward: x (real state after the embedding / first RY), y (after ring + phase),
 * p (final state) as [Re | Im] halves of N * TILE each. nb <= TILE samples are real, the rest 0. */
static void VKD_SUF(tile_forward)(int kind, const tables_t *tb, const VKD_SUF(weights_t) *wt, const R *w,
                                  const R *in, int b0, int nb, R *x, R *yr, R *yi, R *pr, R *pi) {
    int n = tb->n, N = tb->N;
    if (kind == 0) { /* angle: product state of RY(a_q + w[0,q,0]) |0> */
        R c[MAX_QUBITS][TILE], s[MAX_QUBITS][TILE];
        for (int q = 0; q < n; q++)
            for (int t = 0; t < TILE; t++) {
                double h = t < nb ? 0.5 * ((double)in[(size_t)(b0 + t) * n + q] + (double)w[q * 2]) : 0.0;
                c[q][t] = (R)cos(h);
                s[q][t] = (R)sin(h);
            }
        for (int t = 0; t < TILE; t++) x[t] = 1;
        for (int q = 0, size = 1; q < n; q++, size *= 2)
            for (int k = size - 1; k >= 0; k--) {
                R *src = x + (size_t)k * TILE, *hi = x + (size_t)(2 * k + 1) * TILE, *lo = x + (size_t)(2 * k) * TILE;
                for (int t = 0; t < TILE; t++) {
                    R v = src[t];
                    hi[t] = v * s[q][t];
                    lo[t] = v * c[q][t];
                }
            }
    } else { /* amplitude: the state, then RY(w[0,q,0]) on every wire */
        for (int k = 0; k < N; k++)
            for (int t = 0; t < TILE; t++) x[(size_t)k * TILE + t] = t < nb ? in[(size_t)(b0 + t) * N + k] : 0;
        for (int q = 0; q < n; q++) VKD_SUF(ry)(x, n, q, wt->c1[q], wt->s1[q]);
    }
    for (int k = 0; k < N; k++) {
        const R *src = x + (size_t)tb->perm[k] * TILE;
        R cp = wt->cph[k], sp = wt->sph[k];
        for (int t = 0; t < TILE; t++) {
            yr[(size_t)k * TILE + t] = src[t] * cp;
            yi[(size_t)k * TILE + t] = src[t] * sp;
        }
    }
    memcpy(pr, yr, sizeof(R) * N * TILE);
    memcpy(pi, yi, sizeof(R) * N * TILE);
    for (int q = 0; q < n; q++) {
        VKD_SUF(ry)(pr, n, q, wt->c2[q], wt->s2[q]);
        VKD_SUF(ry)(pi, n, q, wt->c2[q], wt->s2[q]);
    }
}

/* Buffers of one tile: x, y (Re, Im), p (Re, Im), lambda (Re, Im) */
static R *VKD_SUF(tile_buffers)(int N) { return malloc(sizeof(R) * (size_t)N * TILE * 7); }

int VKD_SUF(vkd_circuit_forward)(int kind, int n, int B, const R *in, const R *w, R *out) {
    static tables_t tb;
    if (n < 1 || n > MAX_QUBITS) return -2;
    if (tb.n != n) make_tables(&tb, n);
    int N = tb.N;
    VKD_SUF(weights_t) wt;
    R *buf = VKD_SUF(tile_buffers)(N);
    if (!buf || VKD_SUF(prepare)(&wt, &tb, w)) { free(buf); return -1; }
    R *x = buf, *yr = x + N * TILE, *yi = yr + N * TILE, *pr = yi + N * TILE, *pi = pr + N * TILE;
    for (int b0 = 0; b0 < B; b0 += TILE) {
        int nb = B - b0 < TILE ? B - b0 : TILE;
        VKD_SUF(tile_forward)(kind, &tb, &wt, w, in, b0, nb, x, yr, yi, pr, pi);
        R *prob = yr; /* y is not needed any more: reuse it for |psi|^2 */
        for (size_t i = 0; i < (size_t)N * TILE; i++) prob[i] = pr[i] * pr[i] + pi[i] * pi[i];
        for (int q = 0; q < n; q++) {
            R acc[TILE] = {0};
            const signed char *sg = tb.zimg[q];
            for (int k = 0; k < N; k++) {
                const R *pk = prob + (size_t)k * TILE;
                R sgn = (R)sg[k];
                for (int t = 0; t < TILE; t++) acc[t] += sgn * pk[t];
            }
            for (int t = 0; t < nb; t++) out[(size_t)(b0 + t) * n + q] = acc[t];
        }
    }
    VKD_SUF(release)(&wt);
    free(buf);
    return 0;
}

/* g: dL/d<Z> [B, n]. grad_w: [2, n, 2] (double, overwritten). grad_in: dL/d(inputs), [B, n] or [B, N], or NULL. */
int VKD_SUF(vkd_circuit_backward)(int kind, int n, int B, const R *in, const R *w, const R *g, double *grad_w, R *grad_in) {
    static tables_t tb;
    if (n < 1 || n > MAX_QUBITS) return -2;
    if (tb.n != n) make_tables(&tb, n);
    int N = tb.N;
    VKD_SUF(weights_t) wt;
    R *buf = VKD_SUF(tile_buffers)(N);
    if (!buf || VKD_SUF(prepare)(&wt, &tb, w)) { free(buf); return -1; }
    R *x = buf, *yr = x + N * TILE, *yi = yr + N * TILE, *pr = yi + N * TILE, *pi = pr + N * TILE;
    R *lr = pi + N * TILE, *li = lr + N * TILE;
    double g1[MAX_QUBITS] = {0}, gz[MAX_QUBITS] = {0}, g2[MAX_QUBITS] = {0};
    for (int b0 = 0; b0 < B; b0 += TILE) {
        int nb = B - b0 < TILE ? B - b0 : TILE;
        VKD_SUF(tile_forward)(kind, &tb, &wt, w, in, b0, nb, x, yr, yi, pr, pi);
        /* lambda = sum_q g_q O_q psi */
        R gt[MAX_QUBITS][TILE];
        for (int q = 0; q < n; q++)
            for (int t = 0; t < TILE; t++) gt[q][t] = t < nb ? g[(size_t)(b0 + t) * n + q] : 0;
        for (int k = 0; k < N; k++) {
            R s[TILE] = {0};
            for (int q = 0; q < n; q++) {
                R sgn = (R)tb.zimg[q][k];
                for (int t = 0; t < TILE; t++) s[t] += sgn * gt[q][t];
            }
            for (int t = 0; t < TILE; t++) {
                lr[(size_t)k * TILE + t] = s[t] * pr[(size_t)k * TILE + t];
                li[(size_t)k * TILE + t] = s[t] * pi[(size_t)k * TILE + t];
            }
        }
        /* second RY layer: gradients, then lambda back through it */
        for (int q = 0; q < n; q++) {
            R acc[TILE] = {0};
            VKD_SUF(ry_grad)(lr, pr, n, q, acc);
            VKD_SUF(ry_grad)(li, pi, n, q, acc);
            for (int t = 0; t < TILE; t++) g2[q] += acc[t];
        }
        for (int q = 0; q < n; q++) {
            VKD_SUF(ry)(lr, n, q, wt.c2[q], -wt.s2[q]);
            VKD_SUF(ry)(li, n, q, wt.c2[q], -wt.s2[q]);
        }
        /* the phase: dL/dw[0,q,1] = sum_k zring_q(k) (lr yi - li yr); then lambda back to x's basis (real part) */
        R *mu = pr; /* psi is not needed any more */
        for (int k = 0; k < N; k++) {
            double ck = 0.0;
            R cp = wt.cph[k], sp = wt.sph[k];
            R *dst = mu + (size_t)tb.perm[k] * TILE;
            for (int t = 0; t < TILE; t++) {
                size_t i = (size_t)k * TILE + t;
                ck += (double)(lr[i] * yi[i] - li[i] * yr[i]);
                dst[t] = cp * lr[i] + sp * li[i];
            }
            for (int q = 0; q < n; q++) gz[q] += tb.zring[q][k] * ck;
        }
        /* first RY layer (amplitude) or the embedding's RY (angle): same gradient form on real states */
        for (int q = 0; q < n; q++) {
            R acc[TILE] = {0};
            VKD_SUF(ry_grad)(mu, x, n, q, acc);
            for (int t = 0; t < TILE; t++) g1[q] += acc[t];
            if (kind == 0 && grad_in)
                for (int t = 0; t < nb; t++) grad_in[(size_t)(b0 + t) * n + q] = acc[t];
        }
        if (kind == 1 && grad_in) { /* dL/dstate = 2 RY1^T mu */
            for (int q = 0; q < n; q++) VKD_SUF(ry)(mu, n, q, wt.c1[q], -wt.s1[q]);
            for (int t = 0; t < nb; t++)
                for (int k = 0; k < N; k++) grad_in[(size_t)(b0 + t) * N + k] = 2 * mu[(size_t)k * TILE + t];
        }
    }
    for (int q = 0; q < n; q++) {
        grad_w[(0 * n + q) * 2 + 0] = g1[q];
        grad_w[(0 * n + q) * 2 + 1] = gz[q];
        grad_w[(1 * n + q) * 2 + 0] = g2[q];
        grad_w[(1 * n + q) * 2 + 1] = 0.0; /* the second RZ layer cancels in <Z> */
    }
    VKD_SUF(release)(&wt);
    free(buf);
    return 0;
}

#undef R
#endif
