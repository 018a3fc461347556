/* rfw_policy.c: input normalisation, clip and quantisation (docs/relay_agent.md section 3a), the
 * Q-network (section 3b), argmax.
 *
 * Per layer: acc = b[n] + sum_i (x[i] - zp_in) * w[n][i] (exact integers). Hidden layers (1, 2) requantise
 * as ORT's QGemm with int8 output: y = (float)acc * m[n], clamp y to [-128 - zp_out, 127 - zp_out] in
 * float, round half to even, add zp_out. The output layer (3) keeps its output in float, as ORT's QGemm
 * with float output: q[n] = (float)acc * m3[n] (m3[n] = x_scale * w_scale[n]), no clamp, no rounding.
 * The action is the first index of the maximum of q. Written for the compiler's vectoriser at plain -O2 (C99, no intrinsics, no pragmas):
 * fixed trip counts, restrict-qualified locals, four rows per dot-product call sharing the input
 * loads, the weights zero-extended as w + 128 with 128 * sum(x) subtracted afterwards, the
 * requantisation of a whole layer in one loop and rounding by an exact float32 add/subtract instead of
 * a libm call. Every intermediate is the same integer or the same float32 operation as the plain
 * statement above, so the results are bit for bit those of the reference.
 */
#include <string.h>

#include "rfw_internal.h"

/* Round half to even of v in [-256, 256] (already clamped) in the default rounding mode, as
 * nearbyintf: v + 1.5 * 2^23 rounds to an integer (float32 spacing 1 there; ties to the even integer,
 * 1.5 * 2^23 being even), the subtraction is exact. Two float32 additions, evaluated as written (no
 * fast-math, no contraction), so the compiler may vectorize it. */
#define RFW_RNE_MAGIC 12582912.0f

static float rfw_rne(float v)
{
    float r = v + RFW_RNE_MAGIC;
    r = r - RFW_RNE_MAGIC;
    return r;
}

/* Clamp to [lo, hi] in float, round half to even: an integer in [lo, hi]. */
static int32_t rfw_clamp_rne(float y, float lo, float hi)
{
    if (y < lo) {
        y = lo;
    }
    if (y > hi) {
        y = hi;
    }
    return (int32_t)rfw_rne(y);
}

/* ORT's requantization of one accumulator: acc = bias + dot with two's-complement wrap (an int32
 * accumulator, no signed overflow UB), y = (float)acc * m, clamp to [-128 - zp_out, 127 - zp_out],
 * round half to even. Returns the rounded value r; the int8 output is r + zp_out and the next layer's
 * input (output - zp_out) is r itself. */
static int32_t rfw_requant(int32_t dot, int32_t bias, float m, float lo, float hi)
{
    int32_t acc = (int32_t)((uint32_t)bias + (uint32_t)dot);
    return rfw_clamp_rne((float)acc * m, lo, hi);
}

/* Input normalisation, clip (docs/relay_agent.md section 3a) and QuantizeLinear of one feature:
 * q - in_zp = clamp(rne(xn / in_scale), -128 - in_zp, 127 - in_zp); clamping before rounding is
 * equivalent (integer bounds, monotone rounding). NaN maps to the zero point. */
static int16_t rfw_quant_in(float obs, float mean, float inv_std, float clip, float in_scale, float lo,
                            float hi)
{
    float xn = (obs - mean) * inv_std;
    float v;
    if (xn > clip) {
        xn = clip;
    }
    if (xn < -clip) {
        xn = -clip;
    }
    v = xn / in_scale;
    if (v != v) {
        v = 0.0f;
    }
    return (int16_t)rfw_clamp_rne(v, lo, hi);
}

/* Dot products of four weight rows with one input vector, n fixed per function so that the loops
 * vectorize without an epilogue. The int8 weights enter as w + 128 (0..255: zero extension is
 * cheaper than sign extension in SIMD) and the caller subtracts 128 * sum(x): the same integer,
 * exactly (int16 x uint8 products summed in int32, |sum| < 2^24). */
#define RFW_U8(w) ((uint8_t)((uint8_t)(w) ^ 0x80u)) /* w + 128 in 0..255 */
#define RFW_DOT4(NAME, N)                                                                              \
    static void NAME(const int16_t *restrict x, const int8_t *w0, const int8_t *w1, const int8_t *w2,  \
                     const int8_t *w3, int32_t *restrict acc)                                          \
    {                                                                                                  \
        int32_t s0 = 0, s1 = 0, s2 = 0, s3 = 0;                                                        \
        int i;                                                                                         \
        for (i = 0; i < (N); ++i) {                                                                    \
            const int32_t xi = x[i];                                                                   \
            s0 += xi * (int32_t)RFW_U8(w0[i]);                                                         \
            s1 += xi * (int32_t)RFW_U8(w1[i]);                                                         \
            s2 += xi * (int32_t)RFW_U8(w2[i]);                                                         \
            s3 += xi * (int32_t)RFW_U8(w3[i]);                                                         \
        }                                                                                              \
        acc[0] = s0;                                                                                   \
        acc[1] = s1;                                                                                   \
        acc[2] = s2;                                                                                   \
        acc[3] = s3;                                                                                   \
    }

/* Layer 1 rows are 26 long: x is zero-padded to 32 and each row is read as 32 bytes of the w1 object
 * viewed as a flat byte array (the 6 extra bytes belong to the next row and meet zeros in x). The last
 * row has no next row, so it is copied into a zero-padded local first. */
#define RFW_N_OBS_PAD 32
#define RFW_N_MAG (RFW_HISTORY * RFW_N_CH) /* 24 magnitudes, then breaker and counter */

RFW_DOT4(rfw_dot4_32, RFW_N_OBS_PAD)
RFW_DOT4(rfw_dot4_128, RFW_H1)
RFW_DOT4(rfw_dot4_64, RFW_H2)

/* acc (n) -> next layer input x = requantized r (n fixed: vectorizes); corr = 128 * sum(x_in). */
#define RFW_REQUANT_VEC(NAME, N)                                                                       \
    static void NAME(const int32_t *restrict acc, int32_t corr, const int32_t *restrict b,             \
                     const float *restrict m, float lo, float hi, int16_t *restrict x)                 \
    {                                                                                                  \
        int i;                                                                                         \
        for (i = 0; i < (N); ++i) {                                                                    \
            x[i] = (int16_t)rfw_requant(acc[i] - corr, b[i], m[i], lo, hi);                            \
        }                                                                                              \
    }

/* 128 * sum(x) over n entries (|x| <= 255: exact in int32) */
#define RFW_CORR(NAME, N)                                                                              \
    static int32_t NAME(const int16_t *restrict x)                                                     \
    {                                                                                                  \
        int32_t s = 0;                                                                                 \
        int i;                                                                                         \
        for (i = 0; i < (N); ++i) {                                                                    \
            s += x[i];                                                                                 \
        }                                                                                              \
        return 128 * s;                                                                                \
    }

RFW_CORR(rfw_corr_32, RFW_N_OBS_PAD)
RFW_CORR(rfw_corr_128, RFW_H1)
RFW_CORR(rfw_corr_64, RFW_H2)

RFW_REQUANT_VEC(rfw_requant_128, RFW_H1)
RFW_REQUANT_VEC(rfw_requant_64, RFW_H2)

/* On an x86-64 host with GCC and ELF ifuncs (the emulator, the tests), the policy is compiled twice,
 * for the baseline and for AVX2, with everything above inlined into each, and the loader picks the one
 * the CPU runs: the same C, the same integer sums and the same float32 operations in the same order
 * (no FMA: -ffp-contract=off, and AVX2 does not enable it), so the same results bit for bit, with
 * vectors twice as wide. Any other build (a relay's MCU) compiles the plain function. */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__ELF__) && defined(__linux__)
#define RFW_HOST_CLONES __attribute__((flatten, target_clones("avx2", "default")))
#else
#define RFW_HOST_CLONES
#endif

RFW_HOST_CLONES
void rfw_policy_core(const rfw_tables_t *t, const float obs[RFW_N_OBS], float q[RFW_N_ACT],
                     int32_t *action)
{
    int16_t x0[RFW_N_OBS_PAD];
    int8_t wlast[RFW_N_OBS_PAD];
    const int8_t *w1 = (const int8_t *)t->w1; /* char view of the whole w1 object */
    int32_t acc1[RFW_H1];
    int16_t x1[RFW_H1];
    int32_t acc2[RFW_H2];
    int16_t x2[RFW_H2];
    int32_t acc3[12];
    int i, best;
    const float lo0 = (float)(-128 - t->in_zp);
    const float hi0 = (float)(127 - t->in_zp);
    const float clip = t->obs_clip;
    const float in_scale = t->in_scale;

    /* x0 holds q - in_zp */
    for (i = 0; i < RFW_N_MAG; ++i) {
        x0[i] = rfw_quant_in(obs[i], t->obs_mean[i], t->obs_inv_std[i], clip, in_scale, lo0, hi0);
    }
    for (i = RFW_N_MAG; i < RFW_N_OBS; ++i) {
        x0[i] = rfw_quant_in(obs[i], t->obs_mean[i], t->obs_inv_std[i], clip, in_scale, lo0, hi0);
    }
    for (i = RFW_N_OBS; i < RFW_N_OBS_PAD; ++i) {
        x0[i] = 0;
        wlast[i] = 0;
    }
    memcpy(wlast, t->w1[RFW_H1 - 1], RFW_N_OBS);

    for (i = 0; i < RFW_H1 - 4; i += 4) {
        const int8_t *r = w1 + (size_t)i * RFW_N_OBS;
        rfw_dot4_32(x0, r, r + RFW_N_OBS, r + 2 * RFW_N_OBS, r + 3 * RFW_N_OBS, &acc1[i]);
    }
    {
        const int8_t *r = w1 + (size_t)(RFW_H1 - 4) * RFW_N_OBS;
        rfw_dot4_32(x0, r, r + RFW_N_OBS, r + 2 * RFW_N_OBS, wlast, &acc1[RFW_H1 - 4]);
    }
    rfw_requant_128(acc1, rfw_corr_32(x0), t->b1, t->m1, (float)(-128 - t->zp1), (float)(127 - t->zp1), x1);

    for (i = 0; i < RFW_H2; i += 4) {
        rfw_dot4_128(x1, t->w2[i], t->w2[i + 1], t->w2[i + 2], t->w2[i + 3], &acc2[i]);
    }
    rfw_requant_64(acc2, rfw_corr_128(x1), t->b2, t->m2, (float)(-128 - t->zp2), (float)(127 - t->zp2), x2);

    /* 11 rows: 0..3, 4..7, 8..10 (row 10 twice, the copy unused) */
    rfw_dot4_64(x2, t->w3[0], t->w3[1], t->w3[2], t->w3[3], &acc3[0]);
    rfw_dot4_64(x2, t->w3[4], t->w3[5], t->w3[6], t->w3[7], &acc3[4]);
    rfw_dot4_64(x2, t->w3[8], t->w3[9], t->w3[10], t->w3[10], &acc3[8]);
    {
        /* float output: q = (float)acc * m3, acc = bias + dot with two's-complement wrap (int32) */
        const int32_t corr3 = rfw_corr_64(x2);
        best = 0;
        for (i = 0; i < RFW_N_ACT; ++i) {
            const int32_t acc = (int32_t)((uint32_t)t->b3[i] + (uint32_t)(acc3[i] - corr3));
            q[i] = (float)acc * t->m3[i];
            if (q[i] > q[best]) { /* strictly greater: the first maximum wins */
                best = i;
            }
        }
    }
    *action = (int32_t)best;
}

rfw_status_t rfw_policy(const rfw_tables_t *t, const float obs[RFW_N_OBS], float q[RFW_N_ACT],
                        int *action)
{
    int32_t a = 0;
    rfw_status_t s;
    if (t == NULL || obs == NULL || q == NULL || action == NULL) {
        return RFW_E_NULL;
    }
    s = rfw_check_tables_light(t);
    if (s != RFW_OK) {
        return s;
    }
    rfw_policy_core(t, obs, q, &a);
    *action = (int)a;
    return RFW_OK;
}

rfw_status_t rfw_policy_batch(const rfw_tables_t *t, const float *obs, uint32_t n, float *q,
                              int32_t *actions)
{
    uint32_t j;
    rfw_status_t s;
    if (t == NULL || obs == NULL || q == NULL || actions == NULL) {
        return RFW_E_NULL;
    }
    s = rfw_check_tables_light(t);
    if (s != RFW_OK) {
        return s;
    }
    for (j = 0; j < n; ++j) {
        rfw_policy_core(t, obs + (size_t)j * RFW_N_OBS, q + (size_t)j * RFW_N_ACT, &actions[j]);
    }
    return RFW_OK;
}
