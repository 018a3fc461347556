/* rfw_tables.h: the table set one relay policy needs (generated per relay by export/ctables.py).
 *
 * Every table set carries its version, shapes and a checksum; rfw_init() refuses a set whose
 * version, shapes or checksum do not match. Tables are `static const` data in the generated .c file.
 * Network (docs/relay_agent.md section 3b): layers 1 and 2 are int8 with ORT's requantization
 * (m1/zp1, m2/zp2; zero point -128 fuses the ReLU); layer 3 keeps its output in float: the
 * Q-values are q[n] = (float)acc[n] * m3[n]. firmware/layout.py states this layout for Python.
 */
#ifndef RFW_TABLES_H
#define RFW_TABLES_H

#include <stdint.h>

#define RFW_TABLES_VERSION 11u /* 2: obs_clip added; 3: float output layer (zp3, out_scale removed);
                                  4: sup_pu (the overcurrent supervision, doc section 4a);
                                  5: reset_interlock (one commit's layout, superseded);
                                  6: il_pu and il_rel (the reset interlock, section 4a);
                                  7: il_rise and il_k (the interlock's pick-up on a rise);
                                  8: il_v_hold and il_v_rise (no clearing seen under a held voltage);
                                  9: bs_pu, bs_rise, bs_drop, bs_k, bs_delay (the step backstop);
                                  10: dr_rel (the decline reset);
                                  11: mc_on (the monotone countdown) */
#define RFW_N_CH 6          /* i_a i_b i_c v_a v_b v_c */
#define RFW_HISTORY 4       /* m past steps in the observation */
#define RFW_N_OBS 26        /* RFW_HISTORY * RFW_N_CH + breaker + counter */
#define RFW_H1 128
#define RFW_H2 64
#define RFW_N_ACT 11
#define RFW_MAX_SPC 64      /* largest samples-per-cycle a ring can hold */

typedef struct {
    uint32_t version;               /* RFW_TABLES_VERSION */
    uint32_t n_obs, h1, h2, n_act;  /* shapes: RFW_N_OBS, RFW_H1, RFW_H2, RFW_N_ACT */
    uint32_t samples_per_cycle;     /* N of the DFT, <= RFW_MAX_SPC */
    uint32_t tick;                  /* samples per counter unit, 1 .. INT32_MAX */
    double k_ch[RFW_N_CH];          /* DFT magnitude -> per unit, per channel (0 = absent) */
    float sup_pu;                   /* overcurrent supervision (doc section 4a): while the largest phase-
                                       current magnitude (pu) is below it, the action is reset (10);
                                       0 = off; finite, >= 0 */
    float il_pu;                    /* the reset interlock (section 4a): while it holds, a reset (10) is
                                       a countdown (0). It picks up where that magnitude is at or above
                                       il_pu, not below il_rel times its largest RFW_HISTORY - 1 samples
                                       back, and (held before, or at or above il_rise times the
                                       reference); 0 = off; finite, >= 0 */
    float il_rel;                   /* finite, in (0, 1] */
    float il_rise;                  /* finite, >= 0 (0: no rise needed) */
    float il_k;                     /* the reference's step per sample while not held: ref += il_k *
                                       (magnitude - ref); in [0, 1] */
    float il_v_hold;                /* a fall is no clearing while the lowest present phase voltage
                                       (pu) is below il_v_hold and no phase voltage has risen by more
                                       than il_v_rise over RFW_HISTORY - 1 samples; 0 = off; finite, >= 0 */
    float il_v_rise;                /* finite, >= 0 */
    float bs_pu;                    /* the step backstop (section 4a, the step backstop): a definite-time
                                       trip. It picks up where that magnitude is at or above bs_pu and at
                                       or above bs_rise times its reference (bs_drop times it once picked
                                       up), and fires after bs_delay samples picked up; 0 = off; finite,
                                       >= 0 */
    float bs_rise;                  /* finite; where bs_pu > 0: > 0 */
    float bs_drop;                  /* finite; where bs_pu > 0: in (0, bs_rise] */
    float bs_k;                     /* the reference's step per sample while not picked up: ref += bs_k *
                                       (magnitude - ref); in [0, 1] */
    uint32_t bs_delay;              /* samples picked up before it fires; where bs_pu > 0: >= 1 */
    float dr_rel;                   /* the decline reset (section 4a): a counting relay's action is reset
                                       where that magnitude is below dr_rel times its value RFW_HISTORY - 1
                                       samples back; 0 = off; in [0, 1) */
    uint32_t mc_on;                 /* the monotone countdown (section 4a): 1 = a counting relay's "set k"
                                       at or above the units still to run (k * tick >= counter * tick -
                                       phase) is a countdown (0): an armed count is never held or
                                       extended; 0 = off */
    float obs_mean[RFW_N_OBS];      /* input normalization: xn = (obs - mean) * inv_std, */
    float obs_inv_std[RFW_N_OBS];
    float obs_clip;                 /* then xn = min(max(xn, -clip), clip); finite, > 0 (doc 3a) */
    float in_scale;                 /* QuantizeLinear of the network input */
    int32_t in_zp;
    int8_t w1[RFW_H1][RFW_N_OBS];   /* layer 1: weights [out][in], symmetric per-channel int8 */
    int32_t b1[RFW_H1];             /* int32 bias, scale in_scale * w_scale[n] */
    float m1[RFW_H1];               /* requantization multiplier (x_scale * w_scale[n]) / y_scale */
    int32_t zp1;                    /* output zero point (ReLU fused: -128) */
    int8_t w2[RFW_H2][RFW_H1];
    int32_t b2[RFW_H2];
    float m2[RFW_H2];
    int32_t zp2;
    int8_t w3[RFW_N_ACT][RFW_H2];   /* layer 3 (output): float Q-values, not requantized */
    int32_t b3[RFW_N_ACT];
    float m3[RFW_N_ACT];            /* output scale x_scale * w_scale[n] (float32 product):
                                       q[n] = (float)acc[n] * m3[n], no clamp, no rounding */
    uint32_t checksum;              /* CRC-32 (IEEE 802.3, zlib's crc32) over every field above, in order,
                                       each as its little-endian bytes, arrays row-major, no padding */
} rfw_tables_t;

#endif /* RFW_TABLES_H */
