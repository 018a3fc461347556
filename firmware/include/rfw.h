/* rfw.h: nestrelay relay firmware (C99, no heap, no mutable globals, caller-owned state).
 *
 * Semantics: docs/relay_agent.md (front end section 2, observation section 3, network input section
 * 3a, Q-network section 3b: int8 hidden layers with ORT's requantization, float output layer
 * q[n] = (float)acc[n] * m3[n], argmax first maximum; counter machine and trip latch section 4). The
 * breaker model lives in the plant/emulator; the firmware only sees the reported breaker status.
 *
 * Typical use:
 *     rfw_state_t st;  rfw_output_t out;
 *     if (rfw_init(&st, rfw_tables_R5()) != RFW_OK) { ...refuse... }
 *     rfw_prefill(&st, t, prefault_codes, t->samples_per_cycle, 0);   (samples -N .. -1)
 *     for each sample: rfw_step(&st, t, codes, breaker_closed, &out);  -> out.action, out.counter, out.trip
 */
#ifndef RFW_H
#define RFW_H

#include <stdint.h>

#include "rfw_tables.h"

#ifdef __cplusplus
extern "C" {
#endif

#define RFW_VERSION_MAJOR 9 /* 2: float Q-values (tables version 3); 3: overcurrent supervision (tables 4);
                               4: reset interlock (tables 6); 5: its pick-up on a rise (tables 7);
                               6: its voltage hold (tables 8); 7: the step backstop (tables 9);
                               8: the decline reset (tables 10); 9: the monotone countdown (tables 11) */
#define RFW_VERSION_MINOR 0
#define RFW_VERSION_PATCH 0
/* (major << 16) | (minor << 8) | patch */
#define RFW_VERSION_NUMBER ((RFW_VERSION_MAJOR << 16) | (RFW_VERSION_MINOR << 8) | RFW_VERSION_PATCH)

#define RFW_N_SPC_SUPPORTED 8 /* samples_per_cycle in {8, 12, 16, 20, 24, 32, 48, 64} */
#define RFW_ACT_COUNTDOWN 0   /* action 0: countdown / hold */
#define RFW_ACT_RESET 10      /* action 10: reset; 1..9: set the counter */

typedef enum {
    RFW_OK = 0,
    RFW_E_NULL,     /* a required pointer is NULL */
    RFW_E_VERSION,  /* table-set version != RFW_TABLES_VERSION */
    RFW_E_SHAPE,    /* n_obs/h1/h2/n_act differ from the compiled sizes, or unsupported samples_per_cycle */
    RFW_E_CHECKSUM, /* CRC-32 of the table set != its checksum field */
    RFW_E_PARAM,    /* invalid parameter or table value (tick 0, zero point out of int8, non-finite
                       or non-positive scale, bad sample count, ...) */
    RFW_E_ACTION,   /* action outside 0..10 given to a non-tripped counter machine */
    RFW_E_STATE     /* state not initialised / not prefilled / initialised with another table set */
} rfw_status_t;

/* DFT front end (section 2): ring of the last N codes per channel, indexed by n mod N, and the exact
 * integer sums re = sum_k ring[k] C[k], im = sum_k ring[k] S[k] per channel, kept up to date by a
 * sliding update (storing code c at slot j adds (c - ring[j]) * C[j] to re: the same integers). */
typedef struct {
    int16_t ring[RFW_N_CH][RFW_MAX_SPC];
    int64_t re[RFW_N_CH];
    int64_t im[RFW_N_CH];
    int64_t n;             /* absolute number of the next sample */
    uint32_t spc;          /* N */
    uint32_t ready;        /* RFW_READY once prefilled */
    const int32_t *cos_q14; /* points into the firmware's const coefficient tables */
    const int32_t *sin_q14;
} rfw_frontend_t;

/* Counter machine and trip latch (section 4). */
typedef struct {
    int32_t counter; /* 0..9 */
    int32_t active;  /* 0/1 */
    int32_t phase;   /* 0..tick-1 */
    int32_t tripped; /* 0/1, latched */
} rfw_counter_t;

typedef struct {
    uint32_t magic;    /* RFW_READY after rfw_init */
    uint32_t checksum; /* checksum of the table set rfw_init accepted */
    uint32_t prefilled;
    rfw_frontend_t fe;
    float hist[RFW_HISTORY][RFW_N_CH]; /* pu(n-3) .. pu(n), oldest first */
    float il_ref;                      /* the reset interlock's reference current (pu, section 4a) */
    int32_t il_held;                   /* 1 while the reset interlock holds */
    float bs_ref;                      /* the step backstop's reference current (pu, section 4a) */
    int32_t bs_picked;                 /* 1 while the step backstop is picked up */
    int32_t bs_timer;                  /* samples picked up, 0..bs_delay (0 while not picked up) */
    rfw_counter_t cm;
} rfw_state_t;

typedef struct {
    int32_t action;           /* the action the counter machine got: argmax of q (first max wins),
                                 0..10, or countdown (0) where kept or interlocked, or reset (10)
                                 where declined or supervised */
    int32_t kept;             /* 1 if the monotone countdown made the policy's "set k" a countdown (the
                                 counter active and k at or above the units still to run, with mc_on) */
    int32_t declined;         /* 1 if the decline reset made the action a reset (the counter active
                                 and the largest phase current below dr_rel times its value
                                 RFW_HISTORY - 1 samples back) */
    int32_t supervised;       /* 1 if the supervision held the relay (largest phase current < sup_pu) */
    int32_t interlocked;      /* 1 if the reset interlock made the policy's reset a countdown */
    int32_t held;             /* 1 while the reset interlock holds (its pick-up, whatever the action) */
    int32_t backstop;         /* 1 if the step backstop fires at this step (its pick-up has lasted
                                 bs_delay samples, whatever the action and the latch); it trips a
                                 relay not tripped before this step */
    int32_t counter;          /* counter after this step's update (shown in the next observation) */
    int32_t trip;             /* 1 if the trip command is issued at this step */
    int32_t tripped;          /* latched trip state after this step */
    float q[RFW_N_ACT];       /* Q-values (network output, float32: doc section 3b) */
    float obs[RFW_N_OBS];     /* the observation of this step (section 3) */
} rfw_output_t;

#define RFW_READY 0x52465731u /* "RFW1" */

/* Library version, RFW_VERSION_NUMBER. */
uint32_t rfw_version(void);

/* Status name ("RFW_OK", "RFW_E_CHECKSUM", ...); "RFW_E_UNKNOWN" for other values. */
const char *rfw_status_str(rfw_status_t s);

/* CRC-32 (zlib) of every field of t before `checksum`, in struct order, little-endian, no padding.
 * Returns 0 if t is NULL. */
uint32_t rfw_checksum(const rfw_tables_t *t);

/* Validate t (version, shapes, samples_per_cycle supported and <= RFW_MAX_SPC, checksum, tick in 1..INT32_MAX,
 * zero points in int8, finite positive in_scale and obs_clip, finite k_ch >= 0 and sup_pu >= 0,
 * finite il_pu >= 0, il_rel in (0, 1], finite il_rise >= 0, il_k in [0, 1], finite il_v_hold >= 0
 * and il_v_rise >= 0, finite bs_pu >= 0, finite bs_rise and bs_drop, bs_k in [0, 1] and, where
 * bs_pu > 0, bs_rise > 0, 0 < bs_drop <= bs_rise and bs_delay >= 1, dr_rel in [0, 1), mc_on 0 or 1,
 * finite normalisation, multipliers and output scales m3) and reset *st. On failure *st is left
 * with magic 0. */
rfw_status_t rfw_init(rfw_state_t *st, const rfw_tables_t *t);

/* Start an episode: fill the ring with the pre-fault cycle codes[0..n_samples-1] = samples
 * n0 - N .. n0 - 1 in time order (n_samples must equal N = samples_per_cycle; n0 = 0 is the doc's
 * n = -N .. -1, the same convention as trainer/frontend.py FrontEnd.prefill), fill the history with the
 * magnitudes of that ring, set the reset interlock's and the step backstop's references to their
 * largest phase current (not held, not picked up, its timer 0), reset the counter machine. The next
 * rfw_step is sample n0. */
rfw_status_t rfw_prefill(rfw_state_t *st, const rfw_tables_t *t, const int16_t codes[][RFW_N_CH],
                         uint32_t n_samples, int64_t n0);

/* One sample: front end, observation, policy, the monotone countdown (docs/relay_agent.md section 4a:
 * with t->mc_on, a "set k" (1..9) while the counter is active and k * tick >= counter * tick - phase is a
 * countdown, out->kept), the decline reset (section 4a: the
 * action is reset where the counter is active and the largest phase-current magnitude is below
 * t->dr_rel times its value RFW_HISTORY - 1 samples back, out->declined), overcurrent supervision
 * (section 4a: the action is reset while every phase-current magnitude is below t->sup_pu; the reset
 * interlock: with t->il_pu > 0, a reset is a countdown while it holds: the largest at or above
 * t->il_pu, not below t->il_rel times its largest RFW_HISTORY - 1 samples back (a fall that counts
 * only where, with t->il_v_hold > 0, the lowest present phase voltage is at or above t->il_v_hold or
 * a phase voltage has risen by more than t->il_v_rise over those samples), and held at the
 * previous sample or at or above t->il_rise times the reference st->il_ref, which follows the largest
 * by ref += il_k * (largest - ref) while not held and starts at the prefill's), counter machine,
 * and the step backstop (section 4a, the step backstop), whatever the action: with t->bs_pu > 0 it
 * is picked up where the largest is at or above t->bs_pu and at or above t->bs_rise times its
 * reference st->bs_ref (t->bs_drop times it where picked up at the previous sample); its timer
 * counts the samples picked up, up to t->bs_delay (0 where not picked up); the reference follows the
 * largest by ref += bs_k * (largest - ref) while not picked up and starts at the prefill's; it fires
 * (out->backstop) where picked up with the timer at t->bs_delay, and then trips (out->trip, the
 * latch set; counter, active and phase unchanged) a relay not tripped before this step.
 * out may not be NULL. */
rfw_status_t rfw_step(rfw_state_t *st, const rfw_tables_t *t, const int16_t codes[RFW_N_CH],
                      int breaker_closed, rfw_output_t *out);

#define RFW_RUN_MAX_RELAYS 64 /* relays one rfw_run call steps (a feeder's) */

/* A feeder's relays over a block of samples: for k = 0 .. n_samples - 1, rfw_step of relay r = 0 ..
 * n_relays - 1 (in that order) on codes[(k * n_relays + r) * RFW_N_CH ...] (int16, sample-major) with
 * the breaker input breaker_closed[r] (held over the block), its output in out[r]. Stops after the
 * first sample at which any relay issues a trip (out[r].trip), so the caller can act on it before
 * the next sample; *n_run receives the samples run (each relay's last output is that sample's). A
 * status other than RFW_OK stops the block at the failing relay (RFW_E_PARAM: n_relays outside
 * 1 .. RFW_RUN_MAX_RELAYS). */
rfw_status_t rfw_run(rfw_state_t *const st[], const rfw_tables_t *const t[], uint32_t n_relays,
                     const int16_t *codes, uint32_t n_samples, const int32_t breaker_closed[],
                     rfw_output_t out[], uint32_t *n_run);

/* Policy only: normalise, clip, quantise (docs/relay_agent.md section 3a), int8 hidden layers, float
 * output layer (section 3b): q receives the float32 Q-values, action the first index of their
 * maximum. q and action may not be NULL. Checks version, shapes, zero points, in_scale and obs_clip,
 * not the checksum. */
rfw_status_t rfw_policy(const rfw_tables_t *t, const float obs[RFW_N_OBS], float q[RFW_N_ACT],
                        int *action);

/* rfw_policy over n observations (obs row-major [n][RFW_N_OBS], q [n][RFW_N_ACT], actions [n]).
 * Does not re-verify the checksum (call rfw_init or rfw_checksum first). */
rfw_status_t rfw_policy_batch(const rfw_tables_t *t, const float *obs, uint32_t n, float *q,
                              int32_t *actions);

/* Front end on its own: init for N = spc (RFW_E_SHAPE if unsupported), prefill (as rfw_prefill:
 * samples n0 - N .. n0 - 1; pu receives the prefill magnitudes, may be NULL), step (stores codes as
 * sample n = fe->n, returns pu(n), n advances by one). */
rfw_status_t rfw_frontend_init(rfw_frontend_t *fe, uint32_t spc);
rfw_status_t rfw_frontend_prefill(rfw_frontend_t *fe, const double k_ch[RFW_N_CH],
                                  const int16_t codes[][RFW_N_CH], uint32_t n_samples, int64_t n0,
                                  float pu[RFW_N_CH]);
rfw_status_t rfw_frontend_step(rfw_frontend_t *fe, const double k_ch[RFW_N_CH],
                               const int16_t codes[RFW_N_CH], float pu[RFW_N_CH]);

/* Counter machine on its own. rfw_counter_step: *trip = 1 if the trip is issued at this step.
 * A tripped machine ignores every action (section 4); otherwise an action outside 0..10 returns
 * RFW_E_ACTION and leaves the state unchanged. tick >= 1 (RFW_E_PARAM). */
rfw_status_t rfw_counter_reset(rfw_counter_t *c);
rfw_status_t rfw_counter_step(rfw_counter_t *c, uint32_t tick, int action, int *trip);

#ifdef __cplusplus
}
#endif

#endif /* RFW_H */
