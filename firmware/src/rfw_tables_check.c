/* rfw_tables_check.c: table-set validation, CRC-32 checksum, rfw_init, version and status names. */
#include <math.h>
#include <string.h>

#include "rfw_internal.h"

/* ---- CRC-32 (IEEE 802.3, reflected, poly 0xEDB88320; zlib's crc32) ---- */

static uint32_t rfw_crc_byte(uint32_t crc, uint8_t b)
{
    int i;
    crc ^= (uint32_t)b;
    for (i = 0; i < 8; ++i) {
        crc = (crc & 1u) ? ((crc >> 1) ^ 0xEDB88320u) : (crc >> 1);
    }
    return crc;
}

static uint32_t rfw_crc_u32(uint32_t crc, uint32_t v)
{
    crc = rfw_crc_byte(crc, (uint8_t)(v & 0xFFu));
    crc = rfw_crc_byte(crc, (uint8_t)((v >> 8) & 0xFFu));
    crc = rfw_crc_byte(crc, (uint8_t)((v >> 16) & 0xFFu));
    crc = rfw_crc_byte(crc, (uint8_t)((v >> 24) & 0xFFu));
    return crc;
}

static uint32_t rfw_crc_i32s(uint32_t crc, const int32_t *v, size_t n)
{
    size_t i;
    for (i = 0; i < n; ++i) {
        crc = rfw_crc_u32(crc, (uint32_t)v[i]);
    }
    return crc;
}

static uint32_t rfw_crc_f32s(uint32_t crc, const float *v, size_t n)
{
    size_t i;
    uint32_t u;
    for (i = 0; i < n; ++i) {
        memcpy(&u, &v[i], sizeof u);
        crc = rfw_crc_u32(crc, u);
    }
    return crc;
}

static uint32_t rfw_crc_f64s(uint32_t crc, const double *v, size_t n)
{
    size_t i;
    uint64_t u;
    for (i = 0; i < n; ++i) {
        memcpy(&u, &v[i], sizeof u);
        crc = rfw_crc_u32(crc, (uint32_t)(u & 0xFFFFFFFFu));
        crc = rfw_crc_u32(crc, (uint32_t)(u >> 32));
    }
    return crc;
}

static uint32_t rfw_crc_i8s(uint32_t crc, const int8_t *v, size_t n)
{
    size_t i;
    for (i = 0; i < n; ++i) {
        crc = rfw_crc_byte(crc, (uint8_t)v[i]);
    }
    return crc;
}

uint32_t rfw_checksum(const rfw_tables_t *t)
{
    uint32_t c = 0xFFFFFFFFu;
    if (t == NULL) {
        return 0u;
    }
    c = rfw_crc_u32(c, t->version);
    c = rfw_crc_u32(c, t->n_obs);
    c = rfw_crc_u32(c, t->h1);
    c = rfw_crc_u32(c, t->h2);
    c = rfw_crc_u32(c, t->n_act);
    c = rfw_crc_u32(c, t->samples_per_cycle);
    c = rfw_crc_u32(c, t->tick);
    c = rfw_crc_f64s(c, t->k_ch, RFW_N_CH);
    c = rfw_crc_f32s(c, &t->sup_pu, 1u);
    c = rfw_crc_f32s(c, &t->il_pu, 1u);
    c = rfw_crc_f32s(c, &t->il_rel, 1u);
    c = rfw_crc_f32s(c, &t->il_rise, 1u);
    c = rfw_crc_f32s(c, &t->il_k, 1u);
    c = rfw_crc_f32s(c, &t->il_v_hold, 1u);
    c = rfw_crc_f32s(c, &t->il_v_rise, 1u);
    c = rfw_crc_f32s(c, &t->bs_pu, 1u);
    c = rfw_crc_f32s(c, &t->bs_rise, 1u);
    c = rfw_crc_f32s(c, &t->bs_drop, 1u);
    c = rfw_crc_f32s(c, &t->bs_k, 1u);
    c = rfw_crc_u32(c, t->bs_delay);
    c = rfw_crc_f32s(c, &t->dr_rel, 1u);
    c = rfw_crc_u32(c, t->mc_on);
    c = rfw_crc_f32s(c, t->obs_mean, RFW_N_OBS);
    c = rfw_crc_f32s(c, t->obs_inv_std, RFW_N_OBS);
    c = rfw_crc_f32s(c, &t->obs_clip, 1u);
    c = rfw_crc_f32s(c, &t->in_scale, 1u);
    c = rfw_crc_i32s(c, &t->in_zp, 1u);
    c = rfw_crc_i8s(c, &t->w1[0][0], (size_t)RFW_H1 * RFW_N_OBS);
    c = rfw_crc_i32s(c, t->b1, RFW_H1);
    c = rfw_crc_f32s(c, t->m1, RFW_H1);
    c = rfw_crc_i32s(c, &t->zp1, 1u);
    c = rfw_crc_i8s(c, &t->w2[0][0], (size_t)RFW_H2 * RFW_H1);
    c = rfw_crc_i32s(c, t->b2, RFW_H2);
    c = rfw_crc_f32s(c, t->m2, RFW_H2);
    c = rfw_crc_i32s(c, &t->zp2, 1u);
    c = rfw_crc_i8s(c, &t->w3[0][0], (size_t)RFW_N_ACT * RFW_H2);
    c = rfw_crc_i32s(c, t->b3, RFW_N_ACT);
    c = rfw_crc_f32s(c, t->m3, RFW_N_ACT);
    return c ^ 0xFFFFFFFFu;
}

/* ---- validation ---- */

static int rfw_zp_ok(int32_t zp)
{
    return zp >= -128 && zp <= 127;
}

static int rfw_pos_finite(float x)
{
    return isfinite(x) && x > 0.0f;
}

static int rfw_all_finite_f(const float *v, size_t n)
{
    size_t i;
    for (i = 0; i < n; ++i) {
        if (!isfinite(v[i])) {
            return 0;
        }
    }
    return 1;
}

/* The step backstop's fields (section 4a): bs_pu finite >= 0, bs_rise and bs_drop finite, bs_k in
 * [0, 1]; where bs_pu > 0 also bs_rise > 0, 0 < bs_drop <= bs_rise and bs_delay >= 1. */
static int rfw_backstop_ok(const rfw_tables_t *t)
{
    if (!isfinite(t->bs_pu) || t->bs_pu < 0.0f || !isfinite(t->bs_rise) || !isfinite(t->bs_drop) ||
        !isfinite(t->bs_k) || t->bs_k < 0.0f || t->bs_k > 1.0f) {
        return 0;
    }
    return t->bs_pu == 0.0f ||
           (t->bs_rise > 0.0f && t->bs_drop > 0.0f && t->bs_drop <= t->bs_rise && t->bs_delay >= 1u);
}

rfw_status_t rfw_check_tables_light(const rfw_tables_t *t)
{
    if (t == NULL) {
        return RFW_E_NULL;
    }
    if (t->version != RFW_TABLES_VERSION) {
        return RFW_E_VERSION;
    }
    if (t->n_obs != RFW_N_OBS || t->h1 != RFW_H1 || t->h2 != RFW_H2 || t->n_act != RFW_N_ACT) {
        return RFW_E_SHAPE;
    }
    if (!rfw_zp_ok(t->in_zp) || !rfw_zp_ok(t->zp1) || !rfw_zp_ok(t->zp2)) {
        return RFW_E_PARAM;
    }
    if (!rfw_pos_finite(t->in_scale) || !rfw_pos_finite(t->obs_clip) || !isfinite(t->sup_pu) ||
        t->sup_pu < 0.0f || !isfinite(t->il_pu) || t->il_pu < 0.0f || !rfw_pos_finite(t->il_rel) ||
        t->il_rel > 1.0f || !isfinite(t->il_rise) || t->il_rise < 0.0f || !isfinite(t->il_k) ||
        t->il_k < 0.0f || t->il_k > 1.0f || !isfinite(t->il_v_hold) || t->il_v_hold < 0.0f ||
        !isfinite(t->il_v_rise) || t->il_v_rise < 0.0f) {
        return RFW_E_PARAM;
    }
    if (!rfw_backstop_ok(t) || !isfinite(t->dr_rel) || t->dr_rel < 0.0f || t->dr_rel >= 1.0f ||
        t->mc_on > 1u) {
        return RFW_E_PARAM;
    }
    return RFW_OK;
}

static rfw_status_t rfw_check_tables_full(const rfw_tables_t *t)
{
    size_t i;
    rfw_status_t s;
    if (t == NULL) {
        return RFW_E_NULL;
    }
    if (t->version != RFW_TABLES_VERSION) {
        return RFW_E_VERSION;
    }
    if (t->n_obs != RFW_N_OBS || t->h1 != RFW_H1 || t->h2 != RFW_H2 || t->n_act != RFW_N_ACT) {
        return RFW_E_SHAPE;
    }
    if (t->samples_per_cycle > RFW_MAX_SPC || rfw_coeffs_for(t->samples_per_cycle) == NULL) {
        return RFW_E_SHAPE;
    }
    if (rfw_checksum(t) != t->checksum) {
        return RFW_E_CHECKSUM;
    }
    s = rfw_check_tables_light(t);
    if (s != RFW_OK) {
        return s;
    }
    if (t->tick < 1u || t->tick > (uint32_t)INT32_MAX) { /* the counter machine's range (rfw_counter_step) */
        return RFW_E_PARAM;
    }
    for (i = 0; i < RFW_N_CH; ++i) {
        if (!isfinite(t->k_ch[i]) || t->k_ch[i] < 0.0) {
            return RFW_E_PARAM;
        }
    }
    if (!rfw_all_finite_f(t->obs_mean, RFW_N_OBS) || !rfw_all_finite_f(t->obs_inv_std, RFW_N_OBS) ||
        !rfw_all_finite_f(t->m1, RFW_H1) || !rfw_all_finite_f(t->m2, RFW_H2) ||
        !rfw_all_finite_f(t->m3, RFW_N_ACT)) {
        return RFW_E_PARAM;
    }
    return RFW_OK;
}

rfw_status_t rfw_init(rfw_state_t *st, const rfw_tables_t *t)
{
    rfw_status_t s;
    if (st == NULL || t == NULL) {
        return RFW_E_NULL;
    }
    memset(st, 0, sizeof *st);
    s = rfw_check_tables_full(t);
    if (s != RFW_OK) {
        return s;
    }
    s = rfw_frontend_init(&st->fe, t->samples_per_cycle);
    if (s != RFW_OK) {
        return s;
    }
    (void)rfw_counter_reset(&st->cm);
    st->checksum = t->checksum;
    st->prefilled = 0u;
    st->magic = RFW_READY;
    return RFW_OK;
}

uint32_t rfw_version(void)
{
    return (uint32_t)RFW_VERSION_NUMBER;
}

const char *rfw_status_str(rfw_status_t s)
{
    switch (s) {
    case RFW_OK:
        return "RFW_OK";
    case RFW_E_NULL:
        return "RFW_E_NULL";
    case RFW_E_VERSION:
        return "RFW_E_VERSION";
    case RFW_E_SHAPE:
        return "RFW_E_SHAPE";
    case RFW_E_CHECKSUM:
        return "RFW_E_CHECKSUM";
    case RFW_E_PARAM:
        return "RFW_E_PARAM";
    case RFW_E_ACTION:
        return "RFW_E_ACTION";
    case RFW_E_STATE:
        return "RFW_E_STATE";
    default:
        return "RFW_E_UNKNOWN";
    }
}
