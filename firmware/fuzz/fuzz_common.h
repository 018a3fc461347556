/* fuzz_common.h: what every rfw_step output must satisfy, whatever the samples and breaker inputs,
 * for the fuzz targets that step a relay (fuzz_init, fuzz_step). A violation aborts: libFuzzer keeps
 * the input as a crash. */
#ifndef FUZZ_COMMON_H
#define FUZZ_COMMON_H

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "rfw.h"

#define FUZZ_REQUIRE(cond)                                                                            \
    do {                                                                                              \
        if (!(cond)) {                                                                                \
            fprintf(stderr, "%s:%d: invariant failed: %s\n", __FILE__, __LINE__, #cond);              \
            abort();                                                                                  \
        }                                                                                             \
    } while (0)

static inline int fuzz_flag(int32_t v)
{
    return v == 0 || v == 1;
}

/* One step's output against the documented ranges (rfw.h, docs/relay_agent.md section 4):
 * was_tripped is the latch before the step. */
static inline void fuzz_check_output(const rfw_output_t *o, int breaker_closed, int32_t was_tripped)
{
    int i;
    FUZZ_REQUIRE(o->action >= 0 && o->action <= RFW_ACT_RESET);
    FUZZ_REQUIRE(o->counter >= 0 && o->counter <= 9);
    FUZZ_REQUIRE(fuzz_flag(o->kept) && fuzz_flag(o->declined) && fuzz_flag(o->supervised));
    FUZZ_REQUIRE(fuzz_flag(o->interlocked) && fuzz_flag(o->held) && fuzz_flag(o->backstop));
    FUZZ_REQUIRE(fuzz_flag(o->trip) && fuzz_flag(o->tripped));
    FUZZ_REQUIRE(!o->trip || o->tripped);       /* a trip sets the latch */
    FUZZ_REQUIRE(!was_tripped || o->tripped);   /* the latch never clears */
    FUZZ_REQUIRE(!was_tripped || !o->trip);     /* one trip per episode */
    FUZZ_REQUIRE(!o->supervised || o->action == RFW_ACT_RESET);
    FUZZ_REQUIRE(!o->interlocked || o->action == RFW_ACT_COUNTDOWN);
    FUZZ_REQUIRE(o->obs[RFW_HISTORY * RFW_N_CH] == (breaker_closed ? 1.0f : 0.0f));
    for (i = 0; i < RFW_HISTORY * RFW_N_CH; ++i) {
        FUZZ_REQUIRE(!(o->obs[i] < 0.0f)); /* magnitudes (NaN impossible: finite k_ch, exact sums) */
        FUZZ_REQUIRE(!isnan(o->obs[i]));
    }
    for (i = 0; i < RFW_N_ACT; ++i) {
        FUZZ_REQUIRE(!isnan(o->q[i])); /* an int32 accumulator times a finite scale */
    }
}

#endif /* FUZZ_COMMON_H */
