/* The double-DQN gradient step and the greedy forward pass of trainer/dqn.py (ndq.h). Each formula is
 * the one trainer/dqn.py's module docstring and trainer/networks.py state, in the same float32
 * operations; only a matrix product's order of summation is this file's own (input order). */
#include "ndq.h"

#include <float.h>
#include <math.h>
#include <pthread.h>
#include <string.h>

/* On an x86-64 host with GCC and ELF ifuncs the kernel is compiled for the baseline and for FMA (with
 * AVX), and the loader picks the one the CPU runs, the same one on every run of one machine. The FMA
 * clone fuses a multiply and an add where the compiler contracts them (-ffp-contract=fast): its sums
 * round as a BLAS's do and track torch's (tests/test_dqn.py) more closely than separate roundings;
 * the baseline clone rounds each operation, so the two clones differ in the last bits. */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__ELF__) && defined(__linux__)
#define NDQ_CLONES __attribute__((flatten, target_clones("fma", "default")))
#else
#define NDQ_CLONES
#endif

#define ADAM_BETA1 0.9
#define ADAM_BETA2 0.999
#define ADAM_EPS 1e-8
#define FLUSH_EVERY 64      /* steps between flushes of the Adam moments below FLUSH_BELOW */
#define FLUSH_BELOW 1e-30f
#define QAT_AVERAGING 0.01f /* the activation ranges' moving average (trainer/networks.py QAT_AVERAGING) */
#define ACT_CODE_HI 255.0f  /* hidden codes minus the zero point -128: clamp(., 0, 255) */
#define W_QMIN (-128.0f)
#define W_QMAX 127.0f
#define W_SCALE_DIV 254.0   /* symmetric weight scale: 2 max|w| / 254 */
#define ACT_SCALE_DIV 255.0 /* activation scale: a_max / 255 */
#define I32_MIN (-2147483648.0)
#define I32_MAX 2147483647.0

#if defined(__GNUC__)
typedef float v8_t __attribute__((vector_size(32))); /* 8 float32 lanes (GCC's vector extension) */
#endif

typedef struct {
    float *wq; /* (out, in) the weights as the forward pass uses them */
    float *wt; /* (in, out) the same, transposed (the forward product runs along out) */
    float *bq; /* (out) the bias as used */
    float *s;  /* the hidden output's scale (0: plain ReLU; the last layer: 0, unused) */
} layer_t;

static int valid(const ndq_net *n)
{
    int l;
    if (n->n_layers < 1 || n->n_layers > NDQ_MAX_LAYERS) {
        return 0;
    }
    for (l = 0; l <= n->n_layers; ++l) {
        if (n->width[l] < 1) {
            return 0;
        }
    }
    return 1;
}

static int max_width(const ndq_net *n)
{
    int l, m = 0;
    for (l = 0; l <= n->n_layers; ++l) {
        m = n->width[l] > m ? n->width[l] : m;
    }
    return m;
}

size_t ndq_n_params(const ndq_net *n)
{
    size_t p = 0;
    int l;
    for (l = 0; l < n->n_layers; ++l) {
        p += (size_t)n->width[l] * n->width[l + 1] + n->width[l + 1];
    }
    return p;
}

size_t ndq_rounded_size(const ndq_net *n)
{
    size_t r = 0;
    int l;
    for (l = 0; l < n->n_layers; ++l) {
        r += 2 * (size_t)n->width[l] * n->width[l + 1] + n->width[l + 1] + 1;
    }
    return r;
}

size_t ndq_work_size(const ndq_net *n, int rows)
{
    size_t outs = 0, hidden = 0, half = (size_t)(rows + 1) / 2, mw = (size_t)max_width(n);
    int l;
    for (l = 1; l <= n->n_layers; ++l) {
        outs += (size_t)rows * n->width[l];
        hidden += l < n->n_layers ? half * n->width[l] : 0;
    }
    return 2 * ndq_rounded_size(n) + outs + hidden + 2 * (size_t)rows * mw + 3 * half * mw;
}

static layer_t layer_of(const ndq_net *n, float *rounded, int l)
{
    layer_t t;
    int j;
    for (j = 0; j < l; ++j) {
        rounded += 2 * (size_t)n->width[j] * n->width[j + 1] + n->width[j + 1] + 1;
    }
    t.wq = rounded;
    t.wt = t.wq + (size_t)n->width[l] * n->width[l + 1];
    t.bq = t.wt + (size_t)n->width[l] * n->width[l + 1];
    t.s = t.bq + n->width[l + 1];
    return t;
}

static size_t param_offset(const ndq_net *n, int l)
{
    size_t p = 0;
    int j;
    for (j = 0; j < l; ++j) {
        p += (size_t)n->width[j] * n->width[j + 1] + n->width[j + 1];
    }
    return p;
}

static float act_scale(float a_max)
{
    return a_max > 0.0f ? (float)((double)a_max / ACT_SCALE_DIV) : 0.0f;
}

/* The largest |x[i]| (NaN ignored; 0 for none), over eight running maxima (x[i] in maximum i % 8; with
 * GCC's vector extension one vector), then combined: a maximum is exact, so the result is the serial
 * loop's. */
static float abs_max(const float *x, int count)
{
    float m[8] = {0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f}, best = 0.0f;
    int i = 0, q;
#if defined(__GNUC__)
    typedef int32_t v8i_t __attribute__((vector_size(32)));
    const v8i_t mag = {0x7fffffff, 0x7fffffff, 0x7fffffff, 0x7fffffff,
                       0x7fffffff, 0x7fffffff, 0x7fffffff, 0x7fffffff};
    v8_t mv = {0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f}, a;
    for (; i + 8 <= count; i += 8) {
        memcpy(&a, x + i, sizeof a);
        a = (v8_t)((v8i_t)a & mag);
        const v8i_t up = a > mv; /* false for NaN */
        mv = (v8_t)(((v8i_t)a & up) | ((v8i_t)mv & ~up));
    }
    memcpy(m, &mv, sizeof m);
#endif
    for (; i + 8 <= count; i += 8) {
        for (q = 0; q < 8; ++q) {
            const float v = fabsf(x[i + q]);
            m[q] = v > m[q] ? v : m[q];
        }
    }
    for (; i < count; ++i) {
        const float v = fabsf(x[i]);
        m[0] = v > m[0] ? v : m[0];
    }
    for (q = 0; q < 8; ++q) {
        best = m[q] > best ? m[q] : best;
    }
    return best;
}

/* dst (cols, rows) = src (rows, cols) transposed, in 8 x 8 tiles (a full tile's loops unrolled). */
static void transpose(const float *src, int rows, int cols, float *dst)
{
    int r0, c0, r, c;
    for (r0 = 0; r0 < rows; r0 += 8) {
        for (c0 = 0; c0 < cols; c0 += 8) {
            const float *s = src + (size_t)r0 * cols + c0;
            float *d = dst + (size_t)c0 * rows + r0;
            if (r0 + 8 <= rows && c0 + 8 <= cols) {
                for (c = 0; c < 8; ++c) {
                    for (r = 0; r < 8; ++r) {
                        d[(size_t)c * rows + r] = s[(size_t)r * cols + c];
                    }
                }
                continue;
            }
            const int r1 = r0 + 8 < rows ? 8 : rows - r0, c1 = c0 + 8 < cols ? 8 : cols - c0;
            for (c = 0; c < c1; ++c) {
                for (r = 0; r < r1; ++r) {
                    d[(size_t)c * rows + r] = s[(size_t)r * cols + c];
                }
            }
        }
    }
}

/* Layer l of ``params`` as the forward pass uses it (trainer/networks.py): with QAT the per-channel
 * symmetric weight codes times their scales and the bias at its int32 rounding for the input scale
 * s_x (0: float bias); without, the parameters. */
static void round_layer(const ndq_net *n, int l, const float *params, float s_x, float s_out, layer_t t)
{
    const int in = n->width[l], out = n->width[l + 1];
    const float *w = params + param_offset(n, l);
    const float *b = w + (size_t)in * out;
    int o, i;
    for (o = 0; o < out; ++o) {
        const float *wr = w + (size_t)o * in;
        float *qr = t.wq + (size_t)o * in;
        if (!n->qat) {
            memcpy(qr, wr, sizeof(float) * in);
            t.bq[o] = b[o];
            continue;
        }
        const float absmax = abs_max(wr, in);
        double s = ((double)absmax + (double)absmax) / W_SCALE_DIV;
        const float s_w = s < (double)FLT_MIN ? 1.0f : (float)s;
        for (i = 0; i < in; ++i) {
            float code = nearbyintf(wr[i] / s_w) + 0.0f; /* -0 -> +0 */
            code = code < W_QMIN ? W_QMIN : (code > W_QMAX ? W_QMAX : code);
            qr[i] = code * s_w;
        }
        if (s_x > 0.0f) {
            const float s_b = s_x * s_w;
            double code = nearbyint((double)b[o] / (double)s_b);
            code = code < I32_MIN ? I32_MIN : (code > I32_MAX ? I32_MAX : code);
            t.bq[o] = (float)code * s_b;
        } else {
            t.bq[o] = b[o];
        }
    }
    transpose(t.wq, out, in, t.wt);
    *t.s = s_out;
}

/* c[t][0..8V-1] = the sums over p in order of a[t][p] b[p][0..] for T rows t (a: row stride k; b, c: row
 * stride n), T x V vectors of 8 floats held in registers. With GCC's vector extension the vectors are
 * explicit (a vector multiply and add is 8 float32 multiplies and adds: the same results as the plain
 * loops of the other compilers' path). */
#if defined(__GNUC__)
#define NDQ_MM_BLOCK(NAME, T, V)                                                                         \
    static inline void NAME(const float *a, int k, int n, const float *b, float *c)                     \
    {                                                                                                    \
        v8_t acc[T][V];                                                                                  \
        int p, t, u;                                                                                     \
        for (t = 0; t < T; ++t) {                                                                        \
            for (u = 0; u < V; ++u) {                                                                    \
                acc[t][u] = (v8_t){0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f};                      \
            }                                                                                            \
        }                                                                                                \
        for (p = 0; p < k; ++p) {                                                                        \
            v8_t bv[V];                                                                                  \
            for (u = 0; u < V; ++u) {                                                                    \
                memcpy(&bv[u], b + (size_t)p * n + 8 * u, sizeof(v8_t));                                 \
            }                                                                                            \
            for (t = 0; t < T; ++t) {                                                                    \
                const float x = a[(size_t)t * k + p];                                                    \
                for (u = 0; u < V; ++u) {                                                                \
                    acc[t][u] += x * bv[u];                                                              \
                }                                                                                        \
            }                                                                                            \
        }                                                                                                \
        for (t = 0; t < T; ++t) {                                                                        \
            for (u = 0; u < V; ++u) {                                                                    \
                memcpy(c + (size_t)t * n + 8 * u, &acc[t][u], sizeof(v8_t));                             \
            }                                                                                            \
        }                                                                                                \
    }
#else
#define NDQ_MM_BLOCK(NAME, T, V)                                                                         \
    static void NAME(const float *a, int k, int n, const float *b, float *c)                            \
    {                                                                                                    \
        float acc[T][8 * V];                                                                             \
        int p, t, q;                                                                                     \
        for (t = 0; t < T; ++t) {                                                                        \
            for (q = 0; q < 8 * V; ++q) {                                                                \
                acc[t][q] = 0.0f;                                                                        \
            }                                                                                            \
        }                                                                                                \
        for (p = 0; p < k; ++p) {                                                                        \
            for (t = 0; t < T; ++t) {                                                                    \
                const float x = a[(size_t)t * k + p];                                                    \
                for (q = 0; q < 8 * V; ++q) {                                                            \
                    acc[t][q] += x * b[(size_t)p * n + q];                                               \
                }                                                                                        \
            }                                                                                            \
        }                                                                                                \
        for (t = 0; t < T; ++t) {                                                                        \
            for (q = 0; q < 8 * V; ++q) {                                                                \
                c[(size_t)t * n + q] = acc[t][q];                                                        \
            }                                                                                            \
        }                                                                                                \
    }
#endif

/* One column: c[t][0] = sum over p in order of a[t][p] b[p][0], T rows. */
#define NDQ_MM_COLUMN(NAME, T)                                                                           \
    static inline void NAME(const float *a, int k, int n, const float *b, float *c)                     \
    {                                                                                                    \
        float acc[T];                                                                                    \
        int p, t;                                                                                        \
        for (t = 0; t < T; ++t) {                                                                        \
            acc[t] = 0.0f;                                                                               \
        }                                                                                                \
        for (p = 0; p < k; ++p) {                                                                        \
            for (t = 0; t < T; ++t) {                                                                    \
                acc[t] += a[(size_t)t * k + p] * b[(size_t)p * n];                                       \
            }                                                                                            \
        }                                                                                                \
        for (t = 0; t < T; ++t) {                                                                        \
            c[(size_t)t * n] = acc[t];                                                                   \
        }                                                                                                \
    }

NDQ_MM_BLOCK(mm_4x16, 4, 2)
NDQ_MM_BLOCK(mm_4x8, 4, 1)
NDQ_MM_BLOCK(mm_1x16, 1, 2)
NDQ_MM_BLOCK(mm_1x8, 1, 1)
NDQ_MM_COLUMN(mm_4x1, 4)
NDQ_MM_COLUMN(mm_1x1, 1)

/* The last n % 8 columns of a product with k <= PACK_K run 8 wide on a zero-padded copy of them (the
 * padding's lanes are computed and dropped): the same sums in k order as the 8-column blocks, fused
 * alike in the FMA clone. */
#define PACK_K 1024

/* T rows of mm from row r: 16-, then 8-column blocks, then the packed or single columns left. */
#define NDQ_MM_ROWS(T)                                                                                   \
    for (; r + T <= rows; r += T) {                                                                      \
        const float *ar = a + (size_t)r * k;                                                             \
        float *cr = c + (size_t)r * n;                                                                   \
        for (j = 0; j + 16 <= n; j += 16) {                                                              \
            mm_##T##x16(ar, k, n, b + j, cr + j);                                                        \
        }                                                                                                \
        for (; j + 8 <= n; j += 8) {                                                                     \
            mm_##T##x8(ar, k, n, b + j, cr + j);                                                         \
        }                                                                                                \
        if (pack) {                                                                                      \
            mm_##T##x8(ar, k, 8, packed, block);                                                         \
            for (p = 0; p < T; ++p) {                                                                    \
                memcpy(cr + (size_t)p * n + j0, block + p * 8, sizeof(float) * tail);                   \
            }                                                                                            \
            continue;                                                                                    \
        }                                                                                                \
        for (; j < n; ++j) {                                                                             \
            mm_##T##x1(ar, k, n, b + j, cr + j);                                                         \
        }                                                                                                \
    }

/* c (rows, n) = a (rows, k) b (k, n), every sum in k order (blocks of 4 rows, then single rows). */
static void mm(const float *a, int rows, int k, int n, const float *b, float *c)
{
    const int tail = n % 8, j0 = n - tail, pack = tail && k <= PACK_K;
    float packed[PACK_K * 8], block[4 * 8];
    int r = 0, j, p, q;
    if (pack) {
        for (p = 0; p < k; ++p) {
            for (q = 0; q < 8; ++q) {
                packed[p * 8 + q] = q < tail ? b[(size_t)p * n + j0 + q] : 0.0f;
            }
        }
    }
    NDQ_MM_ROWS(4)
    NDQ_MM_ROWS(1)
}

/* h (rows, out) = x (rows, in) W^T, then + b. */
static void dense(const float *x, int rows, int in, int out, layer_t t, float *h)
{
    int r, o;
    mm(x, rows, in, out, t.wt, h);
    for (r = 0; r < rows; ++r) {
        float *hr = h + (size_t)r * out;
        for (o = 0; o < out; ++o) {
            hr[o] += t.bq[o];
        }
    }
}

/* A hidden layer's output in place of its pre-activation h (rows, n): fake-quantized at scale s
 * (``fake_quant`` with the fused ReLU: codes clamp(rint(h / s), 0, 255)), a ReLU for s = 0. mask (the
 * first mask_rows rows; NULL: none) takes the straight-through gradient, 1 inside the clamp (ReLU:
 * where the output is > 0), else 0. */
static void activate(float *h, int rows, int n, float s, float *mask, int mask_rows)
{
    const size_t all = (size_t)rows * n, masked = mask ? (size_t)mask_rows * n : 0;
    size_t j;
    if (s > 0.0f) {
        for (j = 0; j < all; ++j) {
            float code = nearbyintf(h[j] / s);
            if (j < masked) {
                mask[j] = (code >= 0.0f && code <= ACT_CODE_HI) ? 1.0f : 0.0f;
            }
            code = code < 0.0f ? 0.0f : (code > ACT_CODE_HI ? ACT_CODE_HI : code);
            h[j] = code * s;
        }
    } else {
        for (j = 0; j < all; ++j) {
            h[j] = h[j] < 0.0f ? 0.0f : h[j];
            if (j < masked) {
                mask[j] = h[j] > 0.0f ? 1.0f : 0.0f;
            }
        }
    }
}

/* Forward pass of rows inputs through a rounded network; returns the output (rows, n_act), in a or b. */
static float *forward(const ndq_net *n, float *rounded, const float *x, int rows, float *a, float *b)
{
    const float *in = x;
    float *out = a;
    int l;
    for (l = 0; l < n->n_layers; ++l) {
        layer_t t = layer_of(n, rounded, l);
        dense(in, rows, n->width[l], n->width[l + 1], t, out);
        if (l < n->n_layers - 1) {
            activate(out, rows, n->width[l + 1], *t.s, NULL, 0);
        }
        in = out;
        out = out == a ? b : a;
    }
    return (float *)in;
}

static void round_all(const ndq_net *n, const float *params, const float *amax, float *rounded)
{
    float s_x = n->qat ? n->in_scale : 0.0f;
    int l;
    for (l = 0; l < n->n_layers; ++l) {
        const float s_out = (n->qat && l < n->n_layers - 1) ? act_scale(amax[l]) : 0.0f;
        round_layer(n, l, params, s_x, s_out, layer_of(n, rounded, l));
        s_x = s_out;
    }
}

NDQ_CLONES
int ndq_round(const ndq_net *n, int n_cand, const float *params, const float *amax, float *rounded)
{
    const size_t P = ndq_n_params(n), R = ndq_rounded_size(n);
    const int H = n->n_layers - 1;
    int c;
    if (!valid(n) || n_cand < 0) {
        return NDQ_E_SHAPE;
    }
    for (c = 0; c < n_cand; ++c) {
        round_all(n, params + c * P, amax + (size_t)c * H, rounded + c * R);
    }
    return NDQ_OK;
}

NDQ_CLONES
int ndq_forward(const ndq_net *n, int n_cand, const float *rounded, const float *x, int rows, float *q, float *work)
{
    const size_t R = ndq_rounded_size(n), mw = (size_t)max_width(n);
    const int n_obs = n->width[0], n_act = n->width[n->n_layers];
    int c;
    if (!valid(n) || n_cand < 0 || rows < 0) {
        return NDQ_E_SHAPE;
    }
    for (c = 0; c < n_cand; ++c) {
        float *a = work, *b = work + (size_t)rows * mw;
        const float *out = forward(n, (float *)rounded + c * R, x + (size_t)c * rows * n_obs, rows, a, b);
        memcpy(q + (size_t)c * rows * n_act, out, sizeof(float) * rows * n_act);
    }
    return NDQ_OK;
}

static int first_argmax(const float *v, int n)
{
    int j, best = 0;
    for (j = 1; j < n; ++j) {
        best = v[j] > v[best] ? j : best;
    }
    return best;
}

/* The batch's observed range of hidden layer l (``observe_max``): the first maximum as it is, then
 * a <- a + 0.01 (max(m, 0) - a). */
static void observe_max(float *a_max, const float *h, size_t count)
{
    float m = h[0];
    size_t j;
    for (j = 1; j < count; ++j) {
        m = h[j] > m ? h[j] : m;
    }
    m = m > 0.0f ? m : 0.0f;
    *a_max = *a_max == 0.0f ? m : *a_max + QAT_AVERAGING * (m - *a_max);
}

typedef struct {
    float *r_on, *r_tg;                 /* rounded online and target networks */
    float *outs[NDQ_MAX_LAYERS];        /* online outputs (2b, width[l + 1]) */
    float *masks[NDQ_MAX_LAYERS];       /* straight-through masks of the hidden outputs' first b rows */
    float *ta, *tb, *da, *db, *dt;      /* target pass ping-pong (2b, mw); deltas (b, mw) and transposed */
} scratch_t;

static scratch_t scratch_of(const ndq_net *n, int b, float *work)
{
    scratch_t s;
    const size_t R = ndq_rounded_size(n), mw = (size_t)max_width(n);
    int l;
    s.r_on = work;
    s.r_tg = work + R;
    work += 2 * R;
    for (l = 0; l < n->n_layers; ++l) {
        s.outs[l] = work;
        work += (size_t)2 * b * n->width[l + 1];
    }
    for (l = 0; l < n->n_layers - 1; ++l) {
        s.masks[l] = work;
        work += (size_t)b * n->width[l + 1];
    }
    s.ta = work;
    s.tb = s.ta + (size_t)2 * b * mw;
    s.da = s.tb + (size_t)2 * b * mw;
    s.db = s.da + (size_t)b * mw;
    s.dt = s.db + (size_t)b * mw;
    return s;
}

/* One gradient step of one candidate (trainer/dqn.py's module docstring). */
static void step_one(const ndq_net *n, const ndq_hyper *hp, int b, scratch_t s, float *p, float *pt, float *m, float *v,
                     float *g, float *amax, float *amax_t, int64_t *updates, const float *x, const int64_t *act,
                     const float *rew, const float *done, const float *stp, const int64_t *teacher, double *loss_out,
                     float *y)
{
    const int L = n->n_layers, n_act = n->width[L];
    const size_t P = ndq_n_params(n);
    float s_x = n->qat ? n->in_scale : 0.0f;
    const float *in = x;
    int l, r, o;

    /* online: one pass over [obs; next_obs], each hidden range observed on the obs rows first */
    for (l = 0; l < L; ++l) {
        layer_t t = layer_of(n, s.r_on, l);
        const int out = n->width[l + 1];
        round_layer(n, l, p, s_x, 0.0f, t);
        dense(in, 2 * b, n->width[l], out, t, s.outs[l]);
        if (l < L - 1) {
            float sc = 0.0f;
            if (n->qat) {
                observe_max(&amax[l], s.outs[l], (size_t)b * out);
                sc = act_scale(amax[l]);
            }
            *t.s = sc;
            activate(s.outs[l], 2 * b, out, sc, s.masks[l], b);
            s_x = sc;
        }
        in = s.outs[l];
    }
    const float *q_all = s.outs[L - 1], *q_next_o = q_all + (size_t)b * n_act;
    /* target network, its own ranges */
    round_all(n, pt, amax_t, s.r_tg);
    const float *q_t = forward(n, s.r_tg, x, 2 * b, s.ta, s.tb);
    const float *q_next_t = q_t + (size_t)b * n_act;

    const float gamma = hp->gamma, alpha = hp->action_gap_alpha, d_scale = (float)(2.0 / b);
    float *delta = s.da;
    double loss = 0.0;
    memset(delta, 0, sizeof(float) * b * n_act);
    for (r = 0; r < b; ++r) {
        const float *qo = q_next_o + (size_t)r * n_act, *qt = q_next_t + (size_t)r * n_act;
        const float v_next = hp->double_dqn ? qt[first_argmax(qo, n_act)] : qt[first_argmax(qt, n_act)];
        float yr = rew[r] + powf(gamma, stp[r]) * (1.0f - done[r]) * v_next;
        if (alpha != 0.0f) {
            const float *qs = q_t + (size_t)r * n_act;
            yr = yr - alpha * (qs[first_argmax(qs, n_act)] - qs[act[r]]);
        }
        y[r] = yr;
        const float diff = q_all[(size_t)r * n_act + act[r]] - yr;
        loss += (double)diff * (double)diff;
        delta[(size_t)r * n_act + act[r]] = diff * d_scale;
    }
    loss /= b;
    if (hp->teacher_weight != 0.0f) {   /* large margin: +lam/b at the margin-augmented argmax, -lam/b at a_E */
        const float w = (float)((double)hp->teacher_weight / b), margin = hp->teacher_margin;
        double excess_sum = 0.0;
        for (r = 0; r < b; ++r) {
            const int a_e = (int)teacher[r];
            const float *q = q_all + (size_t)r * n_act;
            int best = 0;
            float best_v = 0.0f;
            if (a_e < 0) {
                continue;
            }
            for (o = 0; o < n_act; ++o) {
                const float aug = o == a_e ? q[o] : q[o] + margin;
                if (o == 0 || aug > best_v) {
                    best_v = aug;
                    best = o;
                }
            }
            excess_sum += (double)(best_v - q[a_e]);
            delta[(size_t)r * n_act + best] += w;
            delta[(size_t)r * n_act + a_e] -= w;
        }
        loss += (double)hp->teacher_weight * excess_sum / b;
    }
    *loss_out = loss;

    /* backward through the online network (the first b rows), straight through the rounding */
    for (l = L - 1; l >= 0; --l) {
        const int in_w = n->width[l], out = n->width[l + 1];
        const float *inp = l == 0 ? x : s.outs[l - 1];
        float *gw = g + param_offset(n, l), *gb = gw + (size_t)in_w * out;
        layer_t t = layer_of(n, s.r_on, l);
        float *d_t = s.dt;   /* delta transposed (out, b): gW = delta^T inp */
        transpose(delta, b, out, d_t);
        mm(d_t, out, b, in_w, inp, gw);
        for (o = 0; o < out; ++o) {
            float acc = 0.0f;
            for (r = 0; r < b; ++r) {
                acc += d_t[(size_t)o * b + r];
            }
            gb[o] = acc;
        }
        if (l > 0) {
            float *prev = delta == s.da ? s.db : s.da;
            const float *mask = s.masks[l - 1];
            const size_t all = (size_t)b * in_w;
            size_t j;
            mm(delta, b, out, in_w, t.wq, prev);
            for (j = 0; j < all; ++j) {
                prev[j] *= mask[j];
            }
            delta = prev;
        }
    }

    /* Adam (torch.optim.Adam), the moments' flush, the soft target update */
    const int64_t k = *updates + 1;
    const double bc1 = 1.0 - pow(ADAM_BETA1, (double)k);
    const float bc2_sqrt = (float)sqrt(1.0 - pow(ADAM_BETA2, (double)k));
    const float lr_t = (float)(hp->learning_rate / bc1), one_b1 = (float)(1.0 - ADAM_BETA1),
                b2 = (float)ADAM_BETA2, one_b2 = (float)(1.0 - ADAM_BETA2), eps = (float)ADAM_EPS, tau = hp->tau;
    size_t j;
    for (j = 0; j < P; ++j) {
        const float gj = g[j];
        float t = (gj - m[j]) * one_b1;
        m[j] += t;
        v[j] *= b2;
        t = gj * gj;
        t *= one_b2;
        v[j] += t;
        t = sqrtf(v[j]);
        t /= bc2_sqrt;
        t += eps;
        t = m[j] / t;
        t *= lr_t;
        p[j] -= t;
    }
    if (k % FLUSH_EVERY == 0) {
        for (j = 0; j < P; ++j) {
            m[j] = fabsf(m[j]) < FLUSH_BELOW ? 0.0f : m[j];
            v[j] = v[j] < FLUSH_BELOW ? 0.0f : v[j];
        }
    }
    for (j = 0; j < P; ++j) {
        float t = p[j] - pt[j];
        t *= tau;
        pt[j] += t;
    }
    for (l = 0; l < L - 1; ++l) {
        amax_t[l] = amax[l];   /* the target network takes the online ranges */
    }
    *updates = k;
}

/* One thread's share of ndq_train: candidates first, first + stride, ... (each its own steps, its
 * own scratch), so the results do not depend on how candidates are split over threads. */
typedef struct {
    const ndq_net *n;
    const ndq_hyper *hp;
    int n_cand, first, stride, b;
    const int64_t *n_steps;
    float *params, *params_t, *adam_m, *adam_v, *grad, *amax, *amax_t;
    int64_t *updates;
    const float *x, *rewards, *dones, *steps;
    const int64_t *actions, *teacher;
    double *loss;
    float *last_target, *work;
} train_job;

NDQ_CLONES
static void *train_candidates(void *arg)
{
    const train_job *j = (const train_job *)arg;
    const ndq_net *n = j->n;
    const int H = n->n_layers - 1, b = j->b, C = j->n_cand;
    const size_t P = ndq_n_params(n), row = (size_t)2 * b * n->width[0];
    scratch_t s = scratch_of(n, b, j->work);
    int c, k;
    for (c = j->first; c < C; c += j->stride) {
        for (k = 0; k < j->n_steps[c]; ++k) {
            const size_t kc = (size_t)k * C + c, at = kc * b;
            step_one(n, j->hp, b, s, j->params + c * P, j->params_t + c * P, j->adam_m + c * P, j->adam_v + c * P,
                     j->grad + c * P, j->amax + (size_t)c * H, j->amax_t + (size_t)c * H, j->updates + c,
                     j->x + kc * row, j->actions + at, j->rewards + at, j->dones + at, j->steps + at, j->teacher + at,
                     j->loss + c, j->last_target + (size_t)c * b);
        }
    }
    return NULL;
}

int ndq_train(const ndq_net *n, const ndq_hyper *hp, int n_cand, int k_max, int b, const int64_t *n_steps, float *params,
              float *params_t, float *adam_m, float *adam_v, float *grad, float *amax, float *amax_t,
              int64_t *updates, const float *x, const int64_t *actions, const float *rewards, const float *dones,
              const float *steps, const int64_t *teacher, double *loss, float *last_target, float *work, int n_threads)
{
    int c, k, r, t;
    if (!valid(n) || n_cand < 0 || k_max < 0 || b < 1 || n_threads < 1 || n_threads > NDQ_MAX_THREADS) {
        return NDQ_E_SHAPE;
    }
    const int n_act = n->width[n->n_layers];
    for (c = 0; c < n_cand; ++c) {
        if (n_steps[c] < 0 || n_steps[c] > k_max) {
            return NDQ_E_SHAPE;
        }
        for (k = 0; k < n_steps[c]; ++k) {
            const size_t at = ((size_t)k * n_cand + c) * b;
            for (r = 0; r < b; ++r) {
                if (actions[at + r] < 0 || actions[at + r] >= n_act || teacher[at + r] < -1
                    || teacher[at + r] >= n_act) {
                    return NDQ_E_ACTION;
                }
            }
        }
    }
    int busy = 0;   /* candidates with steps: one of them alone runs on the calling thread */
    for (c = 0; c < n_cand; ++c) {
        busy += n_steps[c] > 0;
    }
    const int T = busy > 1 ? (n_threads < n_cand ? n_threads : n_cand) : 1;   /* n_threads <= NDQ_MAX_THREADS */
    const size_t W = ndq_work_size(n, 2 * b);
    train_job jobs[NDQ_MAX_THREADS];
    pthread_t tid[NDQ_MAX_THREADS];
    int started[NDQ_MAX_THREADS] = {0};
    for (t = 0; t < T; ++t) {
        train_job j = {n, hp, n_cand, t, T, b, n_steps, params, params_t, adam_m, adam_v, grad, amax, amax_t,
                       updates, x, rewards, dones, steps, actions, teacher, loss, last_target, work + (size_t)t * W};
        jobs[t] = j;
    }
    for (t = 1; t < T; ++t) {   /* a thread that cannot start runs its share here below */
        started[t] = pthread_create(&tid[t], NULL, train_candidates, &jobs[t]) == 0;
    }
    train_candidates(&jobs[0]);
    for (t = 1; t < T; ++t) {
        if (started[t]) {
            pthread_join(tid[t], NULL);
        } else {
            train_candidates(&jobs[t]);
        }
    }
    return NDQ_OK;
}
