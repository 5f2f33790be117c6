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
 * other wires); lambda is then carried back through the layer's inverse. The states the backward
 * pass needs come from the forward pass (``save``), or are recomputed per tile when it kept none.
 * The last RY layer's gradients come straight from psi and the seed's real factor (half the work),
 * gates go three wires per pass (fewer passes of a tile through the cache), and <Z> and lambda's
 * seed are built by signed-sum folding (~3 N operations per sample, not n N).
 *
 * Tiles can be shared out over threads: the calling thread and workers kept between calls (see
 * dispatch); scratch memory comes from the calling thread.
 *
 * Compiled twice from this one file (float: suffix _f, double: suffix _d) by including itself.
 */
#ifndef VKD_REAL

#include <limits.h>
#include <math.h>
#if defined(__AVX512F__)
#include <immintrin.h>
#endif
#include <pthread.h>
#include <sched.h>
#include <stdatomic.h>
#include <stdint.h>
#include <time.h>
#include <unistd.h>
#include <stdlib.h>
#include <string.h>

#define TILE 32
#define MAX_QUBITS 12
#define MAX_THREADS 16
#define ZERO_NORM 1e-12 /* = vkd_policy.heads.ZERO_NORM */

typedef struct {
    int n, N;
    int perm[1 << MAX_QUBITS];       /* (ring psi)[j] = psi[perm[j]] */
} tables_t;

int vkd_circuit_tile(void) { return TILE; }

static void make_tables(tables_t *tb, int n) {
    int N = 1 << n;
    tb->n = n;
    tb->N = N;
    for (int k = 0; k < N; k++) {
        int bits[MAX_QUBITS], img = 0;
        for (int q = 0; q < n; q++) bits[q] = (k >> (n - 1 - q)) & 1;
        for (int q = 0; q < n; q++) bits[(q + 1) % n] ^= bits[q];
        for (int q = 0; q < n; q++) img |= bits[q] << (n - 1 - q);
        tb->perm[img] = k;
    }
}

/* the tables for n qubits, made once (calls may come from several threads: ctypes drops the GIL) */
static pthread_mutex_t tables_lock = PTHREAD_MUTEX_INITIALIZER;
static const tables_t *get_tables(int n) {
    static tables_t tables[MAX_QUBITS + 1];
    pthread_mutex_lock(&tables_lock);
    if (tables[n].n != n) make_tables(&tables[n], n);
    pthread_mutex_unlock(&tables_lock);
    return &tables[n];
}

/* Worker threads, kept between calls: a thread created per call cost 10-130 us here (more when the
 * other core had gone idle), twice per training step. A worker spins for SPIN_NS after its task
 * (a training loop calls again within a millisecond), then sleeps on a condition variable. One
 * call at a time uses the pool (``dispatch``). Fork safety (pthread_atfork, below): a fork waits
 * until no call is inside the pool or the tables' lock (the forking thread takes every lock first),
 * so a child never inherits a lock held by a thread it does not have; the child starts with no
 * workers and fresh locks, and makes its own workers on its first call. */
#define SPIN_NS 300000L

typedef void *(*task_fn)(void *);
static struct {
    pthread_mutex_t dispatch, lock;
    pthread_cond_t wake;
    pid_t pid;
    int workers;
    pthread_t ids[MAX_THREADS];
    task_fn fn[MAX_THREADS];
    void *arg[MAX_THREADS];
    atomic_uint task_gen[MAX_THREADS]; /* worker i has a task in generation task_gen[i] */
    unsigned start_gen[MAX_THREADS];   /* the generation when worker i was started */
    atomic_uint gen;
    atomic_int pending;
} pool = {PTHREAD_MUTEX_INITIALIZER, PTHREAD_MUTEX_INITIALIZER, PTHREAD_COND_INITIALIZER};

static long elapsed_ns(const struct timespec *t0) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (t.tv_sec - t0->tv_sec) * 1000000000L + (t.tv_nsec - t0->tv_nsec);
}

static void *pool_worker(void *index) {
    int i = (int)(intptr_t)index;
    unsigned seen = pool.start_gen[i]; /* not gen itself: it may have moved on before this line runs */
    for (;;) {
        struct timespec t0;
        clock_gettime(CLOCK_MONOTONIC, &t0);
        for (int spins = 0; atomic_load(&pool.gen) == seen; spins++) {
            if ((spins & 63) == 63 && elapsed_ns(&t0) > SPIN_NS) {
                pthread_mutex_lock(&pool.lock);
                while (atomic_load(&pool.gen) == seen) pthread_cond_wait(&pool.wake, &pool.lock);
                pthread_mutex_unlock(&pool.lock);
                break;
            }
        }
        seen = atomic_load(&pool.gen);
        if (atomic_load(&pool.task_gen[i]) == seen) { /* else: no task for it this time */
            pool.fn[i](pool.arg[i]);
            atomic_fetch_sub(&pool.pending, 1);
        }
    }
    return NULL;
}

/* Runs fn(args[j]) for j < count: j = 0 on the calling thread, the others on pool workers (or here,
 * if a worker cannot be started). */
static void dispatch(int count, task_fn fn, void *args, size_t stride) {
    pthread_mutex_lock(&pool.dispatch);
    if (pool.pid != getpid()) { /* first use, or a forked child: no workers of its own */
        pool.pid = getpid();
        pool.workers = 0;
        pthread_mutex_init(&pool.lock, NULL);
        pthread_cond_init(&pool.wake, NULL);
    }
    while (pool.workers < count - 1) {
        pool.start_gen[pool.workers] = atomic_load(&pool.gen);
        if (pthread_create(&pool.ids[pool.workers], NULL, pool_worker, (void *)(intptr_t)pool.workers) != 0) break;
        pthread_detach(pool.ids[pool.workers]);
        pool.workers++;
    }
    int remote = count - 1 < pool.workers ? count - 1 : pool.workers;
    unsigned next = atomic_load(&pool.gen) + 1;
    atomic_store(&pool.pending, remote);
    for (int j = 0; j < remote; j++) {
        pool.fn[j] = fn;
        pool.arg[j] = (char *)args + stride * (j + 1);
        atomic_store(&pool.task_gen[j], next); /* after fn and arg: a worker that sees it sees them */
    }
    pthread_mutex_lock(&pool.lock);
    atomic_store(&pool.gen, next);
    pthread_cond_broadcast(&pool.wake);
    pthread_mutex_unlock(&pool.lock);
    fn(args);
    for (int j = remote + 1; j < count; j++) fn((char *)args + stride * j); /* no worker for these */
    while (atomic_load(&pool.pending) > 0) sched_yield();
    pthread_mutex_unlock(&pool.dispatch);
}

/* pthread_atfork handlers, registered when the library is loaded. Lock order: tables, dispatch,
 * lock (dispatch never takes the tables' lock and workers take only pool.lock, so no cycle). */
static void fork_prepare(void) {
    pthread_mutex_lock(&tables_lock);
    pthread_mutex_lock(&pool.dispatch);
    pthread_mutex_lock(&pool.lock);
}

static void fork_parent(void) {
    pthread_mutex_unlock(&pool.lock);
    pthread_mutex_unlock(&pool.dispatch);
    pthread_mutex_unlock(&tables_lock);
}

static void fork_child(void) { /* one thread now, the one that forked and holds every lock */
    pool.pid = getpid();
    pool.workers = 0; /* the parent's workers do not exist here */
    atomic_store(&pool.pending, 0);
    pthread_mutex_unlock(&pool.lock);
    pthread_mutex_init(&pool.lock, NULL);
    pthread_cond_init(&pool.wake, NULL); /* waiters were workers of the parent */
    pthread_mutex_unlock(&pool.dispatch);
    pthread_mutex_unlock(&tables_lock);
}

__attribute__((constructor)) static void register_fork_handlers(void) {
    pthread_atfork(fork_prepare, fork_parent, fork_child);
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

/* Layers: wires several at a time over quads (two wires) or octets (three, below) of amplitudes,
 * one pass over memory instead of two or three (the gates of a layer commute). A quad: k0 (both
 * bits 0), k1 (+ wire q+1), k2 (+ wire q), k3. */
#define QUADS(N, n, q, ...)                                                                \
    do {                                                                                   \
        int s1_ = 1 << ((n) - 1 - (q)), s2_ = s1_ >> 1;                                    \
        for (int base_ = 0; base_ < (N); base_ += 2 * s1_)                                 \
            for (int k_ = base_; k_ < base_ + s2_; k_++) {                                 \
                size_t i0 = (size_t)k_ * TILE, i1 = (size_t)(k_ + s2_) * TILE;             \
                size_t i2 = (size_t)(k_ + s1_) * TILE, i3 = (size_t)(k_ + s1_ + s2_) * TILE; \
                __VA_ARGS__                                                                \
            }                                                                              \
    } while (0)

/* one quad of samples (see QUADS) through RY(a) on wire q and RY(b) on wire q+1. Separate restrict
 * pointers: the compiler then vectorises the TILE loop without run-time overlap checks. */
static inline void VKD_SUF(ry_quad)(R *restrict x0, R *restrict x1, R *restrict x2, R *restrict x3,
                                     R ca, R sa, R cb, R sb) {
    for (int t = 0; t < TILE; t++) {
        R u0 = x0[t], u1 = x1[t], u2 = x2[t], u3 = x3[t];
        R v0 = ca * u0 - sa * u2, v2 = sa * u0 + ca * u2, v1 = ca * u1 - sa * u3, v3 = sa * u1 + ca * u3;
        x0[t] = cb * v0 - sb * v1;
        x1[t] = sb * v0 + cb * v1;
        x2[t] = cb * v2 - sb * v3;
        x3[t] = sb * v2 + cb * v3;
    }
}

/* Three wires (q, q+1, q+2) per pass over octets of amplitudes: k + o_q s1 + o_{q+1} s2 + o_{q+2} s3
 * with octet index o = 4 o_q + 2 o_{q+1} + o_{q+2}. (A pass streams the tile through the cache once:
 * fewer passes, less traffic.) */
#define OCTS(N, n, q, ...)                                                                 \
    do {                                                                                   \
        int s1_ = 1 << ((n) - 1 - (q)), s2_ = s1_ >> 1, s3_ = s1_ >> 2;                    \
        for (int base_ = 0; base_ < (N); base_ += 2 * s1_)                                 \
            for (int k_ = base_; k_ < base_ + s3_; k_++) {                                 \
                size_t o_[8];                                                              \
                for (int j_ = 0; j_ < 8; j_++)                                             \
                    o_[j_] = (size_t)(k_ + (j_ >> 2) * s1_ + ((j_ >> 1) & 1) * s2_ + (j_ & 1) * s3_) * TILE; \
                __VA_ARGS__                                                                \
            }                                                                              \
    } while (0)

/* RY(a), RY(b), RY(c) on the octet's wires (u0..u7 -> r0..r7; cs, sn: the three cos / sin) */
#define OCT_MATH                                                                                     \
    R a0 = cs[0] * u0 - sn[0] * u4, a4 = sn[0] * u0 + cs[0] * u4, a1 = cs[0] * u1 - sn[0] * u5;      \
    R a5 = sn[0] * u1 + cs[0] * u5, a2 = cs[0] * u2 - sn[0] * u6, a6 = sn[0] * u2 + cs[0] * u6;      \
    R a3 = cs[0] * u3 - sn[0] * u7, a7 = sn[0] * u3 + cs[0] * u7;                                    \
    R b0 = cs[1] * a0 - sn[1] * a2, b2 = sn[1] * a0 + cs[1] * a2, b1 = cs[1] * a1 - sn[1] * a3;      \
    R b3 = sn[1] * a1 + cs[1] * a3, b4 = cs[1] * a4 - sn[1] * a6, b6 = sn[1] * a4 + cs[1] * a6;      \
    R b5 = cs[1] * a5 - sn[1] * a7, b7 = sn[1] * a5 + cs[1] * a7;                                    \
    R r0 = cs[2] * b0 - sn[2] * b1, r1 = sn[2] * b0 + cs[2] * b1, r2 = cs[2] * b2 - sn[2] * b3;      \
    R r3 = sn[2] * b2 + cs[2] * b3, r4 = cs[2] * b4 - sn[2] * b5, r5 = sn[2] * b4 + cs[2] * b5;      \
    R r6 = cs[2] * b6 - sn[2] * b7, r7 = sn[2] * b6 + cs[2] * b7;

/* one octet of a tile, in place (x + o[j]: amplitude j's TILE samples) */
static inline void VKD_SUF(ry_oct)(R *restrict x0, R *restrict x1, R *restrict x2, R *restrict x3, R *restrict x4,
                                    R *restrict x5, R *restrict x6, R *restrict x7, const R *cs, const R *sn) {
    for (int t = 0; t < TILE; t++) {
        R u0 = x0[t], u1 = x1[t], u2 = x2[t], u3 = x3[t], u4 = x4[t], u5 = x5[t], u6 = x6[t], u7 = x7[t];
        OCT_MATH
        x0[t] = r0; x1[t] = r1; x2[t] = r2; x3[t] = r3; x4[t] = r4; x5[t] = r5; x6[t] = r6; x7[t] = r7;
    }
}

/* one octet from src (i0..i7) into another tile (d0..d7) */
static inline void VKD_SUF(ry_oct_to)(const R *restrict i0, const R *restrict i1, const R *restrict i2,
                                       const R *restrict i3, const R *restrict i4, const R *restrict i5,
                                       const R *restrict i6, const R *restrict i7, R *restrict d0, R *restrict d1,
                                       R *restrict d2, R *restrict d3, R *restrict d4, R *restrict d5, R *restrict d6,
                                       R *restrict d7, const R *cs, const R *sn) {
    for (int t = 0; t < TILE; t++) {
        R u0 = i0[t], u1 = i1[t], u2 = i2[t], u3 = i3[t], u4 = i4[t], u5 = i5[t], u6 = i6[t], u7 = i7[t];
        OCT_MATH
        d0[t] = r0; d1[t] = r1; d2[t] = r2; d3[t] = r3; d4[t] = r4; d5[t] = r5; d6[t] = r6; d7[t] = r7;
    }
}

/* rows [nb, N] (row-major, one sample per row) -> tile x [N, TILE], samples nb.. of the tile 0 */
static void VKD_SUF(rows_to_tile)(const R *restrict rows, int N, int nb, R *restrict x) {
#if defined(__AVX512F__)
    if (sizeof(R) == 4 && nb == TILE && TILE % 16 == 0 && N % 16 == 0) { /* 16 x 16 blocks in registers */
        for (int t0 = 0; t0 < TILE; t0 += 16)
            for (int k0 = 0; k0 < N; k0 += 16) {
                __m512 r[16], u[16];
                for (int i = 0; i < 16; i++) r[i] = _mm512_loadu_ps((const float *)(rows + (size_t)(t0 + i) * N + k0));
                for (int i = 0; i < 16; i += 2) {
                    u[i] = _mm512_unpacklo_ps(r[i], r[i + 1]);
                    u[i + 1] = _mm512_unpackhi_ps(r[i], r[i + 1]);
                }
                for (int i = 0; i < 16; i += 4) {
                    r[i] = _mm512_shuffle_ps(u[i], u[i + 2], 0x44);
                    r[i + 1] = _mm512_shuffle_ps(u[i], u[i + 2], 0xEE);
                    r[i + 2] = _mm512_shuffle_ps(u[i + 1], u[i + 3], 0x44);
                    r[i + 3] = _mm512_shuffle_ps(u[i + 1], u[i + 3], 0xEE);
                }
                for (int i = 0; i < 4; i++) {
                    u[i] = _mm512_shuffle_f32x4(r[i], r[i + 4], 0x88);
                    u[i + 4] = _mm512_shuffle_f32x4(r[i], r[i + 4], 0xDD);
                    u[i + 8] = _mm512_shuffle_f32x4(r[i + 8], r[i + 12], 0x88);
                    u[i + 12] = _mm512_shuffle_f32x4(r[i + 8], r[i + 12], 0xDD);
                }
                for (int i = 0; i < 8; i++) {
                    r[i] = _mm512_shuffle_f32x4(u[i], u[i + 8], 0x88);
                    r[i + 8] = _mm512_shuffle_f32x4(u[i], u[i + 8], 0xDD);
                }
                for (int i = 0; i < 16; i++) _mm512_storeu_ps((float *)(x + (size_t)(k0 + i) * TILE + t0), r[i]);
            }
        return;
    }
#endif
    /* in blocks of 16 amplitudes: the 16 lines written stay in cache */
    for (int k0 = 0; k0 < N; k0 += 16) {
        int k1 = k0 + 16 < N ? k0 + 16 : N;
        for (int t = 0; t < TILE; t++)
            for (int k = k0; k < k1; k++) x[(size_t)k * TILE + t] = t < nb ? rows[(size_t)t * N + k] : 0;
    }
}

/* RY(angle_q) on every wire of the real tiles a (and b, if not NULL); sign -1: the inverse layer.
 * With src_a (and src_b): the layer of src_a written to a (the first pass reads src, then in place). */
static void VKD_SUF(ry_layer_from)(R *a, R *b, const R *src_a, const R *src_b, int n, const R *c, const R *s,
                                   R sign) {
    int N = 1 << n, q = 0;
    for (; q + 2 < n; q += 3) {
        R cs[3] = {c[q], c[q + 1], c[q + 2]}, sn[3] = {sign * s[q], sign * s[q + 1], sign * s[q + 2]};
        for (int h = 0; h < (b ? 2 : 1); h++) {
            R *x = h ? b : a;
            const R *src = h ? src_b : src_a;
            if (src)
                OCTS(N, n, q, {
                    VKD_SUF(ry_oct_to)(src + o_[0], src + o_[1], src + o_[2], src + o_[3], src + o_[4], src + o_[5],
                                       src + o_[6], src + o_[7], x + o_[0], x + o_[1], x + o_[2], x + o_[3], x + o_[4],
                                       x + o_[5], x + o_[6], x + o_[7], cs, sn);
                });
            else
                OCTS(N, n, q, {
                    VKD_SUF(ry_oct)(x + o_[0], x + o_[1], x + o_[2], x + o_[3], x + o_[4], x + o_[5], x + o_[6],
                                    x + o_[7], cs, sn);
                });
        }
        src_a = src_b = NULL;
    }
    if (src_a) { /* fewer than 3 wires: copy, then in place */
        memcpy(a, src_a, sizeof(R) * N * TILE);
        if (b) memcpy(b, src_b, sizeof(R) * N * TILE);
    }
    for (; q + 1 < n; q += 2) {
        R ca = c[q], sa = sign * s[q], cb = c[q + 1], sb = sign * s[q + 1];
        for (int h = 0; h < (b ? 2 : 1); h++) {
            R *x = h ? b : a;
            QUADS(N, n, q, { VKD_SUF(ry_quad)(x + i0, x + i1, x + i2, x + i3, ca, sa, cb, sb); });
        }
    }
    if (q < n) {
        VKD_SUF(ry)(a, n, q, c[q], sign * s[q]);
        if (b) VKD_SUF(ry)(b, n, q, c[q], sign * s[q]);
    }
}

static void VKD_SUF(ry_layer)(R *a, R *b, int n, const R *c, const R *s, R sign) {
    VKD_SUF(ry_layer_from)(a, b, NULL, NULL, n, c, s, sign);
}

static inline void VKD_SUF(ry_quad_grad)(const R *restrict l0, const R *restrict l1, const R *restrict l2,
                                          const R *restrict l3, const R *restrict p0, const R *restrict p1,
                                          const R *restrict p2, const R *restrict p3, R *restrict ga, R *restrict gb) {
    for (int t = 0; t < TILE; t++) {
        ga[t] += l2[t] * p0[t] - l0[t] * p2[t] + l3[t] * p1[t] - l1[t] * p3[t]; /* wire q: pairs (0, 2), (1, 3) */
        gb[t] += l1[t] * p0[t] - l0[t] * p1[t] + l3[t] * p2[t] - l2[t] * p3[t]; /* wire q+1: pairs (0, 1), (2, 3) */
    }
}

/* per wire q and sample t: sum over the wire's pairs of (l1 p0 - l0 p1), for real tiles l, p */
static void VKD_SUF(ry_layer_grad)(const R *restrict l, const R *restrict p, int n, R out[MAX_QUBITS][TILE]) {
    int N = 1 << n, q = 0;
    for (int w = 0; w < n; w++)
        for (int t = 0; t < TILE; t++) out[w][t] = 0;
    for (; q + 1 < n; q += 2) {
        R *ga = out[q], *gb = out[q + 1];
        QUADS(N, n, q, { VKD_SUF(ry_quad_grad)(l + i0, l + i1, l + i2, l + i3, p + i0, p + i1, p + i2, p + i3, ga, gb); });
    }
    if (q < n) VKD_SUF(ry_grad)(l, p, n, q, out[q]);
}

/* ev[q][t] = sum_j z_q(j) a[j][t] for every wire q, destroying a: taken wire by wire from the
 * lowest bit as differences of pairs while the pairs' sums fold the array in half (~3 N operations
 * per sample instead of n N). */
static void VKD_SUF(signed_sums)(R *restrict a, int n, R ev[MAX_QUBITS][TILE]) {
    for (int q = n - 1, size = 1 << n; q >= 0; q--, size /= 2) {
        R acc[TILE] = {0};
        for (int m = 0; m < size / 2; m++) {
            const R *a0 = a + (size_t)2 * m * TILE, *a1 = a0 + TILE;
            R *dst = a + (size_t)m * TILE; /* m < 2m: written after its pair is read */
            for (int t = 0; t < TILE; t++) {
                R u = a0[t], v = a1[t];
                acc[t] += u - v;
                dst[t] = u + v;
            }
        }
        for (int t = 0; t < TILE; t++) ev[q][t] = acc[t];
    }
}

/* <Z_q> of a tile, all wires: sum_j z_q(j) |psi[perm[j]]|^2 (the last ring folded in). tmp: N * TILE. */
static void VKD_SUF(readout)(const tables_t *tb, const R *restrict pr, const R *restrict pi, R *restrict tmp,
                             R ev[MAX_QUBITS][TILE]) {
    for (int j = 0; j < tb->N; j++) {
        const R *ar = pr + (size_t)tb->perm[j] * TILE, *ai = pi + (size_t)tb->perm[j] * TILE;
        R *dst = tmp + (size_t)j * TILE;
        for (int t = 0; t < TILE; t++) dst[t] = ar[t] * ar[t] + ai[t] * ai[t];
    }
    VKD_SUF(signed_sums)(tmp, tb->n, ev);
}

/* The last RY layer's gradients from the adjoint seed lambda = S' psi (S' real: sum_q g_q times the
 * read-out sign, per amplitude): per pair of wire q, Re(lambda^dagger J psi) = (S'_1 - S'_0) Re(psi_0^* psi_1),
 * half the work of the general form and no lambda needed. */
static void VKD_SUF(seed_grad)(const R *restrict S, const R *restrict pr, const R *restrict pi, int n,
                               R out[MAX_QUBITS][TILE]) {
    int N = 1 << n, q = 0;
    for (int w = 0; w < n; w++)
        for (int t = 0; t < TILE; t++) out[w][t] = 0;
    for (; q + 1 < n; q += 2) {
        R ga[TILE] = {0}, gb[TILE] = {0};
        QUADS(N, n, q, {
            for (int t = 0; t < TILE; t++) {
                R s0 = S[i0 + t], s1 = S[i1 + t], s2 = S[i2 + t], s3 = S[i3 + t];
                R r0 = pr[i0 + t], r1 = pr[i1 + t], r2 = pr[i2 + t], r3 = pr[i3 + t];
                R m0 = pi[i0 + t], m1 = pi[i1 + t], m2 = pi[i2 + t], m3 = pi[i3 + t];
                ga[t] += (s2 - s0) * (r0 * r2 + m0 * m2) + (s3 - s1) * (r1 * r3 + m1 * m3);
                gb[t] += (s1 - s0) * (r0 * r1 + m0 * m1) + (s3 - s2) * (r2 * r3 + m2 * m3);
            }
        });
        for (int t = 0; t < TILE; t++) {
            out[q][t] = ga[t];
            out[q + 1][t] = gb[t];
        }
    }
    if (q < n) {
        int stride = 1 << (n - 1 - q);
        for (int base = 0; base < N; base += 2 * stride)
            for (int k = base; k < base + stride; k++) {
                size_t i0 = (size_t)k * TILE, i1 = (size_t)(k + stride) * TILE;
                for (int t = 0; t < TILE; t++)
                    out[q][t] += (S[i1 + t] - S[i0 + t]) * (pr[i0 + t] * pr[i1 + t] + pi[i0 + t] * pi[i1 + t]);
            }
    }
}

/* lambda = S' psi carried back through the last RY layer (lr, li: the result) */
static void VKD_SUF(seed_back)(R *restrict lr, R *restrict li, const R *restrict S, const R *restrict pr,
                               const R *restrict pi, int n, const R *c, const R *s) {
    for (size_t i = 0; i < ((size_t)TILE << n); i++) {
        lr[i] = S[i] * pr[i];
        li[i] = S[i] * pi[i];
    }
    VKD_SUF(ry_layer)(lr, li, n, c, s, -1);
}

typedef struct {
    R c1[MAX_QUBITS], s1[MAX_QUBITS];  /* first RY layer (amplitude; the angle head's joins its embedding) */
    R c2[MAX_QUBITS], s2[MAX_QUBITS];  /* second RY layer */
    R *cph, *sph;                      /* first RZ layer: cos/sin of the phase, in ring order */
} VKD_SUF(weights_t);

static int VKD_SUF(prepare)(VKD_SUF(weights_t) *wt, const tables_t *tb, const R *w) {
    int n = tb->n, N = tb->N;
    wt->cph = malloc(sizeof(R) * N);
    wt->sph = malloc(sizeof(R) * N);  /* release() frees both, also after a failure here */
    if (!wt->cph || !wt->sph) return -1;
    for (int q = 0; q < n; q++) {
        wt->c1[q] = (R)cos(0.5 * w[(0 * n + q) * 2 + 0]);
        wt->s1[q] = (R)sin(0.5 * w[(0 * n + q) * 2 + 0]);
        wt->c2[q] = (R)cos(0.5 * w[(1 * n + q) * 2 + 0]);
        wt->s2[q] = (R)sin(0.5 * w[(1 * n + q) * 2 + 0]);
    }
    /* e^{i phi(m)}, phi(m) = -1/2 sum_q w[0,q,1] z_q(m), as a product over wires (n cos / sin, not N),
     * built wire by wire as the lowest bit so far; then taken in ring order */
    double *er = malloc(sizeof(double) * 2 * N), *ei = er ? er + N : NULL;
    if (!er) return -1;
    er[0] = 1.0;
    ei[0] = 0.0;
    for (int q = 0, size = 1; q < n; q++, size *= 2) {
        double h = 0.5 * (double)w[(0 * n + q) * 2 + 1], c = cos(h), s = sin(h);
        for (int m = size - 1; m >= 0; m--) { /* bit 0: e^{-ih}, bit 1: e^{+ih} */
            double r = er[m], i = ei[m];
            er[2 * m] = r * c + i * s;
            ei[2 * m] = i * c - r * s;
            er[2 * m + 1] = r * c - i * s;
            ei[2 * m + 1] = i * c + r * s;
        }
    }
    for (int k = 0; k < N; k++) {
        wt->cph[k] = (R)er[tb->perm[k]];
        wt->sph[k] = (R)ei[tb->perm[k]];
    }
    free(er);
    return 0;
}

static void VKD_SUF(release)(VKD_SUF(weights_t) *wt) {
    free(wt->cph);
    free(wt->sph);
}

/* Each sample (column t < nb) of the tile divided by its L2 norm; a norm below ZERO_NORM gives the
 * uniform state (the rule of vkd_policy.heads: AmplitudeEmbedding of phi = 0 would divide by 0). */
static void VKD_SUF(normalise)(R *restrict x, int N, int nb) {
    R ss[TILE] = {0}, scale[TILE];
    unsigned char zero[TILE];
    int any_zero = 0;
    for (int k = 0; k < N; k++)
        for (int t = 0; t < TILE; t++) ss[t] += x[(size_t)k * TILE + t] * x[(size_t)k * TILE + t];
    for (int t = 0; t < TILE; t++) {
        R norm = (R)sqrt((double)ss[t]);
        zero[t] = t < nb && norm < (R)ZERO_NORM;
        scale[t] = t < nb && norm >= (R)ZERO_NORM ? (R)1 / norm : 0;
        any_zero |= zero[t];
    }
    for (int k = 0; k < N; k++)
        for (int t = 0; t < TILE; t++) x[(size_t)k * TILE + t] *= scale[t];
    if (any_zero)
        for (int t = 0; t < nb; t++)
            if (zero[t])
                for (int k = 0; k < N; k++) x[(size_t)k * TILE + t] = (R)(1.0 / sqrt((double)N));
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
    } else { /* amplitude: the state (kind 2: normalised here), then RY(w[0,q,0]) on every wire */
        VKD_SUF(rows_to_tile)(in + (size_t)b0 * N, N, nb, x);
        if (kind == 2) VKD_SUF(normalise)(x, N, nb);
        VKD_SUF(ry_layer)(x, NULL, n, wt->c1, wt->s1, 1);
    }
    for (int k = 0; k < N; k++) {
        const R *src = x + (size_t)tb->perm[k] * TILE;
        R cp = wt->cph[k], sp = wt->sph[k];
        for (int t = 0; t < TILE; t++) {
            yr[(size_t)k * TILE + t] = src[t] * cp;
            yi[(size_t)k * TILE + t] = src[t] * sp;
        }
    }
    VKD_SUF(ry_layer_from)(pr, pi, yr, yi, n, wt->c2, wt->s2, 1);
}

/* One call's work, split over threads by tiles. save: NULL, or [tiles][3][N][TILE] states (x, psi Re,
 * psi Im) written by the forward pass and read by the backward pass (y = ring + phase of x is not
 * kept: the backward pass takes it from x on the fly, and 3 arrays a tile stay in L2 where 5 did not). */
typedef struct {
    int kind, B;
    const tables_t *tb;
    const VKD_SUF(weights_t) *wt;
    const R *in, *w, *g;
    R *out, *grad_in, *save;
    R *buf; /* this job's scratch (allocated by the calling thread: see run) */
    const R *saved;
    int tile_begin, tile_end;
    double g1[MAX_QUBITS], gz[MAX_QUBITS], g2[MAX_QUBITS];
} VKD_SUF(job_t);

static void VKD_SUF(forward_tiles)(VKD_SUF(job_t) *job) {
    const tables_t *tb = job->tb;
    int n = tb->n, N = tb->N;
    size_t NT = (size_t)N * TILE;
    R *buf = job->buf; /* y Re, y Im, read-out scratch [, x, psi] */
    R *yr = buf, *yi = buf + NT, *tmp = buf + 2 * NT;
    for (int tile = job->tile_begin; tile < job->tile_end; tile++) {
        int b0 = tile * TILE, nb = job->B - b0 < TILE ? job->B - b0 : TILE;
        R *x = job->save ? job->save + (size_t)tile * 3 * NT : buf + 3 * NT, *pr = x + NT, *pi = pr + NT;
        VKD_SUF(tile_forward)(job->kind, tb, job->wt, job->w, job->in, b0, nb, x, yr, yi, pr, pi);
        R ev[MAX_QUBITS][TILE];
        VKD_SUF(readout)(tb, pr, pi, tmp, ev);
        for (int q = 0; q < n; q++)
            for (int t = 0; t < nb; t++) job->out[(size_t)(b0 + t) * n + q] = ev[q][t];
    }
}

static void VKD_SUF(backward_tiles)(VKD_SUF(job_t) *job) {
    const tables_t *tb = job->tb;
    const VKD_SUF(weights_t) *wt = job->wt;
    int n = tb->n, N = tb->N, kind = job->kind;
    R *buf = job->buf; /* lambda Re, Im, mu, cz [, recomputed x, y, psi] */
    for (int tile = job->tile_begin; tile < job->tile_end; tile++) {
        int b0 = tile * TILE, nb = job->B - b0 < TILE ? job->B - b0 : TILE;
        const R *x, *pr, *pi;
        R *lr = buf, *li = lr + N * TILE, *mu = li + N * TILE, *cz = mu + N * TILE;
        if (job->saved) {
            x = job->saved + (size_t)tile * 3 * N * TILE;
            pr = x + N * TILE;
        } else { /* recompute the forward states */
            R *xs = cz + N * TILE;
            VKD_SUF(tile_forward)(kind, tb, wt, job->w, job->in, b0, nb, xs, xs + N * TILE, xs + 2 * N * TILE,
                                  xs + 3 * N * TILE, xs + 4 * N * TILE);
            x = xs;
            pr = xs + 3 * N * TILE;
        }
        pi = pr + N * TILE;
        /* lambda = sum_q g_q O_q psi */
        R gt[MAX_QUBITS][TILE];
        for (int q = 0; q < n; q++)
            for (int t = 0; t < TILE; t++) gt[q][t] = t < nb ? job->g[(size_t)(b0 + t) * n + q] : 0;
        /* S[j] = sum_q g_q z_q(j), built wire by wire (each new wire the lowest bit so far); then
         * lambda[perm[j]] = S[j] psi[perm[j]] (the read-out signs are z_q(image[k])) */
        R *S = mu;
        for (int t = 0; t < TILE; t++) S[t] = 0;
        for (int q = 0, size = 1; q < n; q++, size *= 2)
            for (int m = size - 1; m >= 0; m--) {
                R *src = S + (size_t)m * TILE, *d0 = S + (size_t)2 * m * TILE, *d1 = d0 + TILE;
                for (int t = 0; t < TILE; t++) {
                    R v = src[t];
                    d1[t] = v - gt[q][t];
                    d0[t] = v + gt[q][t];
                }
            }
        R *Sp = cz; /* S' = S in psi's order */
        for (int j = 0; j < N; j++)
            memcpy(Sp + (size_t)tb->perm[j] * TILE, S + (size_t)j * TILE, sizeof(R) * TILE);
        /* second RY layer: gradients, then lambda back through it */
        R acc[MAX_QUBITS][TILE];
        VKD_SUF(seed_grad)(Sp, pr, pi, n, acc);
        for (int q = 0; q < n; q++)
            for (int t = 0; t < TILE; t++) job->g2[q] += acc[q][t];
        VKD_SUF(seed_back)(lr, li, Sp, pr, pi, n, wt->c2, wt->s2);
        /* the phase: dL/dw[0,q,1] = sum_k z_q(perm[k]) (lr yi - li yr) with y[k] = x[perm[k]] e^{i phi_k};
         * then lambda back to x's basis (real part) */
        for (int k = 0; k < N; k++) {
            R cp = wt->cph[k], sp = wt->sph[k];
            size_t i = (size_t)k * TILE, j = (size_t)tb->perm[k] * TILE;
            for (int t = 0; t < TILE; t++) {
                cz[j + t] = x[j + t] * (lr[i + t] * sp - li[i + t] * cp);
                mu[j + t] = cp * lr[i + t] + sp * li[i + t];
            }
        }
        R ez[MAX_QUBITS][TILE];
        VKD_SUF(signed_sums)(cz, n, ez);
        for (int q = 0; q < n; q++)
            for (int t = 0; t < TILE; t++) job->gz[q] += ez[q][t];
        /* first RY layer (amplitude) or the embedding's RY (angle): same gradient form on real states */
        VKD_SUF(ry_layer_grad)(mu, x, n, acc);
        for (int q = 0; q < n; q++) {
            for (int t = 0; t < TILE; t++) job->g1[q] += acc[q][t];
            if (kind == 0 && job->grad_in)
                for (int t = 0; t < nb; t++) job->grad_in[(size_t)(b0 + t) * n + q] = acc[q][t];
        }
        if (kind == 1 && job->grad_in) { /* dL/dstate = 2 RY1^T mu (kind 2: no input gradient) */
            VKD_SUF(ry_layer)(mu, NULL, n, wt->c1, wt->s1, -1);
            for (int t = 0; t < nb; t++)
                for (int k = 0; k < N; k++) job->grad_in[(size_t)(b0 + t) * N + k] = 2 * mu[(size_t)k * TILE + t];
        }
    }
}

static void *VKD_SUF(forward_thread)(void *job) { VKD_SUF(forward_tiles)(job); return NULL; }
static void *VKD_SUF(backward_thread)(void *job) { VKD_SUF(backward_tiles)(job); return NULL; }

/* Runs the tiles of ``base`` on up to ``threads`` threads (the caller's thread included), each with
 * ``scratch`` values of scratch space; returns the number of jobs (their accumulators to be summed
 * by the caller), or -1 when out of memory. The scratch is allocated here, by the calling thread:
 * a fresh thread's own large malloc went to a new arena and cost page faults on every call. */
static int VKD_SUF(run)(VKD_SUF(job_t) *jobs, const VKD_SUF(job_t) *base, int threads, size_t scratch,
                        void *(*body)(void *), R **mem) {
    int tiles = (base->B + TILE - 1) / TILE;
    if (threads > tiles) threads = tiles;
    if (threads < 1) threads = 1;
    if (threads > MAX_THREADS) threads = MAX_THREADS;
    *mem = malloc(sizeof(R) * scratch * threads);
    if (!*mem) return -1;
    for (int j = 0; j < threads; j++) {
        jobs[j] = *base;
        jobs[j].tile_begin = tiles * j / threads;
        jobs[j].tile_end = tiles * (j + 1) / threads;
        jobs[j].buf = *mem + scratch * j;
    }
    if (threads == 1)
        body(&jobs[0]);
    else
        dispatch(threads, body, jobs, sizeof(jobs[0]));
    return threads;
}

/* out: <Z> [B, n]. save: NULL, or room for the states the backward pass reuses (see job_t). */
int VKD_SUF(vkd_circuit_forward)(int kind, int n, int B, const R *in, const R *w, R *out, R *save, int threads) {
    if (n < 1 || n > MAX_QUBITS) return -2;
    /* a last guard: circuit_c.py checks shapes, dtypes and sizes before every call */
    if (kind < 0 || kind > 2 || B < 0 || B > INT_MAX - TILE || !w || (B > 0 && (!in || !out))) return -3;
    const tables_t *tb = get_tables(n);
    VKD_SUF(weights_t) wt;
    if (VKD_SUF(prepare)(&wt, tb, w)) { VKD_SUF(release)(&wt); return -1; }
    VKD_SUF(job_t) base = {0}, jobs[MAX_THREADS];
    base.kind = kind; base.B = B; base.tb = tb; base.wt = &wt; base.in = in; base.w = w;
    base.out = out; base.save = save;
    R *mem = NULL;
    int used = VKD_SUF(run)(jobs, &base, threads, (size_t)tb->N * TILE * (save ? 3 : 6), VKD_SUF(forward_thread), &mem);
    int failed = used < 0;
    free(mem);
    VKD_SUF(release)(&wt);
    return failed ? -1 : 0;
}

/* g: dL/d<Z> [B, n]. grad_w: [2, n, 2] (double, overwritten). grad_in: dL/d(inputs), [B, n] or
 * [B, N], or NULL. saved: the forward pass's states, or NULL (then recomputed). */
int VKD_SUF(vkd_circuit_backward)(int kind, int n, int B, const R *in, const R *w, const R *g, double *grad_w,
                                  R *grad_in, const R *saved, int threads) {
    if (n < 1 || n > MAX_QUBITS) return -2;
    if (kind < 0 || kind > 2 || B < 0 || B > INT_MAX - TILE || !w || !grad_w || (B > 0 && (!in || !g))) return -3;
    const tables_t *tb = get_tables(n);
    VKD_SUF(weights_t) wt;
    if (VKD_SUF(prepare)(&wt, tb, w)) { VKD_SUF(release)(&wt); return -1; }
    VKD_SUF(job_t) base = {0}, jobs[MAX_THREADS];
    base.kind = kind; base.B = B; base.tb = tb; base.wt = &wt; base.in = in; base.w = w; base.g = g;
    base.grad_in = grad_in; base.saved = saved;
    R *mem = NULL;
    int used = VKD_SUF(run)(jobs, &base, threads, (size_t)tb->N * TILE * (saved ? 4 : 9), VKD_SUF(backward_thread), &mem);
    int failed = used < 0;
    for (int q = 0; q < n; q++) {
        double g1 = 0, gz = 0, g2 = 0; /* summed in job order: the same result for any timing */
        for (int j = 0; j < used; j++) { g1 += jobs[j].g1[q]; gz += jobs[j].gz[q]; g2 += jobs[j].g2[q]; }
        grad_w[(0 * n + q) * 2 + 0] = g1;
        grad_w[(0 * n + q) * 2 + 1] = gz;
        grad_w[(1 * n + q) * 2 + 0] = g2;
        grad_w[(1 * n + q) * 2 + 1] = 0.0; /* the second RZ layer cancels in <Z> */
    }
    free(mem);
    VKD_SUF(release)(&wt);
    return failed ? -1 : 0;
}

#undef R
#endif
