/* rfw_step.c: episode start (prefill) and the per-sample step: front end, observation (section 3),
 * policy, overcurrent supervision and reset interlock (section 4a), counter machine, step backstop
 * (section 4a). */
#include <stdint.h>
#include <string.h>

#include "rfw_internal.h"

static rfw_status_t rfw_state_check(const rfw_state_t *st, const rfw_tables_t *t)
{
    if (st->magic != RFW_READY || st->checksum != t->checksum || st->fe.spc != t->samples_per_cycle ||
        t->tick < 1u) {
        return RFW_E_STATE;
    }
    return RFW_OK;
}

/* The largest phase-current magnitude of pu (an absent phase is 0). */
static float rfw_i_max(const float pu[RFW_N_CH])
{
    float i_max = pu[0];
    if (pu[1] > i_max) {
        i_max = pu[1];
    }
    if (pu[2] > i_max) {
        i_max = pu[2];
    }
    return i_max;
}

/* Section 4a: 1 while the largest phase-current magnitude is below the supervision level (float32
 * compares; sup_pu 0: never, magnitudes are >= 0). */
static int rfw_supervised(const rfw_tables_t *t, const float pu[RFW_N_CH])
{
    return rfw_i_max(pu) < t->sup_pu;
}

/* Section 4a: 1 where a fall of the current may be a clearing by the voltage: the hold off
 * (il_v_hold 0), the lowest present phase voltage of pu at or above il_v_hold (none present: 1), or a
 * phase voltage risen from pu_old by more than il_v_rise (float32 differences). */
static int rfw_voltage_released(const rfw_tables_t *t, const float pu[RFW_N_CH], const float pu_old[RFW_N_CH])
{
    int ch;
    int any = 0;
    float v_low = 0.0f;
    if (!(t->il_v_hold > 0.0f)) {
        return 1;
    }
    for (ch = RFW_N_CH / 2; ch < RFW_N_CH; ++ch) {
        if (pu[ch] - pu_old[ch] > t->il_v_rise) {
            return 1;
        }
        if (pu[ch] > 0.0f && (!any || pu[ch] < v_low)) {
            v_low = pu[ch];
            any = 1;
        }
    }
    return !any || v_low >= t->il_v_hold;
}

/* Section 4a, the reset interlock's pick-up after this sample (st->il_held, returned), with i the
 * largest phase-current magnitude of pu and i_old that of pu_old (RFW_HISTORY - 1 samples back):
 *     falling = i < il_rel * i_old and rfw_voltage_released
 *     held = il_pu > 0 and i >= il_pu and not falling and (held before or i >= il_rise * ref)
 * then, where not held, ref = ref + il_k * (i - ref). float32: each product and sum rounded (the
 * build has -ffp-contract=off), as trainer.relay_rules.ResetInterlock. */
static int rfw_interlock_step(rfw_state_t *st, const rfw_tables_t *t, const float pu[RFW_N_CH],
                              const float pu_old[RFW_N_CH])
{
    const float i = rfw_i_max(pu);
    const int falling = i < t->il_rel * rfw_i_max(pu_old) && rfw_voltage_released(t, pu, pu_old);
    const int rise = i >= t->il_rise * st->il_ref;
    st->il_held = t->il_pu > 0.0f && i >= t->il_pu && !falling && (st->il_held || rise);
    if (!st->il_held) {
        st->il_ref = st->il_ref + t->il_k * (i - st->il_ref);
    }
    return st->il_held;
}

/* Section 4a, the step backstop, after this sample (st->bs_picked, st->bs_timer, st->bs_ref), with i
 * the largest phase-current magnitude of pu:
 *     picked = bs_pu > 0 and i >= bs_pu and i >= (bs_drop if picked before else bs_rise) * ref
 *     timer  = min(timer + 1, bs_delay) where picked, else 0
 * then, where not picked, ref = ref + bs_k * (i - ref). Returns whether it fires: picked and timer >=
 * bs_delay. float32: each product and sum rounded (-ffp-contract=off), as
 * trainer.relay_rules.StepBackstop. The int32 timer stops at INT32_MAX (a bs_delay beyond it never fires,
 * 2^31 samples: days at any supported rate). */
static int rfw_backstop_step(rfw_state_t *st, const rfw_tables_t *t, const float pu[RFW_N_CH])
{
    const float i = rfw_i_max(pu);
    const float rise = st->bs_picked ? t->bs_drop : t->bs_rise;
    st->bs_picked = t->bs_pu > 0.0f && i >= t->bs_pu && i >= rise * st->bs_ref;
    if (!st->bs_picked) {
        st->bs_timer = 0;
        st->bs_ref = st->bs_ref + t->bs_k * (i - st->bs_ref);
        return 0;
    }
    if ((uint32_t)st->bs_timer < t->bs_delay && st->bs_timer < INT32_MAX) {
        ++st->bs_timer;
    }
    return (uint32_t)st->bs_timer >= t->bs_delay;
}

rfw_status_t rfw_prefill(rfw_state_t *st, const rfw_tables_t *t, const int16_t codes[][RFW_N_CH],
                         uint32_t n_samples, int64_t n0)
{
    float pu[RFW_N_CH];
    uint32_t h;
    rfw_status_t s;
    if (st == NULL || t == NULL || codes == NULL) {
        return RFW_E_NULL;
    }
    s = rfw_state_check(st, t);
    if (s != RFW_OK) {
        return s;
    }
    s = rfw_frontend_prefill(&st->fe, t->k_ch, codes, n_samples, n0, pu);
    if (s != RFW_OK) {
        return s;
    }
    for (h = 0; h < RFW_HISTORY; ++h) {
        memcpy(st->hist[h], pu, sizeof pu);
    }
    st->il_ref = rfw_i_max(pu);
    st->il_held = 0;
    st->bs_ref = st->il_ref;
    st->bs_picked = 0;
    st->bs_timer = 0;
    (void)rfw_counter_reset(&st->cm);
    st->prefilled = RFW_READY;
    return RFW_OK;
}

rfw_status_t rfw_step(rfw_state_t *st, const rfw_tables_t *t, const int16_t codes[RFW_N_CH],
                      int breaker_closed, rfw_output_t *out)
{
    float pu[RFW_N_CH];
    uint32_t h;
    int trip = 0;
    int32_t action = 0;
    int32_t was_tripped;
    rfw_status_t s;
    if (st == NULL || t == NULL || codes == NULL || out == NULL) {
        return RFW_E_NULL;
    }
    s = rfw_state_check(st, t);
    if (s != RFW_OK) {
        return s;
    }
    if (st->prefilled != RFW_READY) {
        return RFW_E_STATE;
    }
    s = rfw_frontend_step(&st->fe, t->k_ch, codes, pu);
    if (s != RFW_OK) {
        return s;
    }
    for (h = 0; h + 1u < RFW_HISTORY; ++h) {
        memcpy(st->hist[h], st->hist[h + 1u], sizeof st->hist[h]);
    }
    memcpy(st->hist[RFW_HISTORY - 1], pu, sizeof pu);

    for (h = 0; h < RFW_HISTORY; ++h) {
        memcpy(&out->obs[h * RFW_N_CH], st->hist[h], sizeof st->hist[h]);
    }
    out->obs[RFW_HISTORY * RFW_N_CH] = breaker_closed ? 1.0f : 0.0f;
    /* the counter units still to run: counter - phase / tick (float32; the counter at tick 1) */
    out->obs[RFW_HISTORY * RFW_N_CH + 1] = (float)st->cm.counter - (float)st->cm.phase / (float)t->tick;

    rfw_policy_core(t, out->obs, out->q, &action);
    /* section 4a, the monotone countdown, first: a counting relay never holds or extends its count */
    out->kept = t->mc_on && st->cm.active && action >= 1 && action <= 9 &&
                (int64_t)action * (int64_t)t->tick >= (int64_t)st->cm.counter * (int64_t)t->tick - st->cm.phase;
    if (out->kept) {
        action = RFW_ACT_COUNTDOWN;
    }
    /* section 4a, the decline reset, before the supervision: a counting relay whose current falls */
    out->declined = st->cm.active && rfw_i_max(pu) < t->dr_rel * rfw_i_max(st->hist[0]);
    if (out->declined) {
        action = RFW_ACT_RESET;
    }
    out->held = rfw_interlock_step(st, t, pu, st->hist[0]);
    out->backstop = rfw_backstop_step(st, t, pu);
    out->supervised = rfw_supervised(t, pu);
    out->interlocked = !out->supervised && out->held && action == RFW_ACT_RESET;   /* supervision first */
    if (out->supervised) {
        action = RFW_ACT_RESET;
    }
    if (out->interlocked) {
        action = RFW_ACT_COUNTDOWN;
    }
    was_tripped = st->cm.tripped;
    s = rfw_counter_step(&st->cm, t->tick, (int)action, &trip);
    if (s != RFW_OK) {
        return s; /* unreachable: argmax is 0..10 */
    }
    if (out->backstop && !was_tripped) { /* the backstop's direct trip: the latch only */
        st->cm.tripped = 1;
        trip = 1;
    }
    out->action = action;
    out->counter = st->cm.counter;
    out->trip = trip;
    out->tripped = st->cm.tripped;
    return RFW_OK;
}
