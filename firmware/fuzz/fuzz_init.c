/* fuzz_init.c: libFuzzer target for rfw_init on arbitrary table bytes.
 *
 * Input: the bytes of an rfw_tables_t (zero-filled where the input is shorter), then samples to step:
 * per sample one byte of breaker input and six int16 codes (little-endian), up to FUZZ_MAX_STEPS.
 * rfw_init runs on the bytes as given and, where only their checksum is refused (a random one almost
 * always is), again with the checksum field set to rfw_checksum of the bytes, so that every later
 * check is reached. A refused
 * set must leave the state with magic 0 (rfw.h); an accepted one must prefill (a zero cycle at
 * sample 0) and step through the samples without an error, its outputs in their documented ranges
 * (fuzz_common.h), and its policy must run. */
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#include "fuzz_common.h"

#define FUZZ_MAX_STEPS 8          /* samples stepped after an accepted init (the policy dominates) */
#define FUZZ_SAMPLE_BYTES (1 + 2 * RFW_N_CH)

static int16_t fuzz_i16(const uint8_t *p)
{
    return (int16_t)(uint16_t)((uint16_t)p[0] | (uint16_t)((uint16_t)p[1] << 8));
}

static void fuzz_accepted(rfw_state_t *st, const rfw_tables_t *t, const uint8_t *samples, size_t size)
{
    static const int16_t zeros[RFW_MAX_SPC][RFW_N_CH];
    rfw_output_t out;
    float q[RFW_N_ACT];
    int action = -1;
    size_t k;
    memset(&out, 0, sizeof out);
    FUZZ_REQUIRE(rfw_prefill(st, t, zeros, t->samples_per_cycle, 0) == RFW_OK);
    for (k = 0; k < FUZZ_MAX_STEPS && (k + 1u) * FUZZ_SAMPLE_BYTES <= size; ++k) {
        const uint8_t *p = samples + k * FUZZ_SAMPLE_BYTES;
        int16_t codes[RFW_N_CH];
        const int32_t was_tripped = st->cm.tripped;
        const int closed = p[0] & 1;
        int ch;
        for (ch = 0; ch < RFW_N_CH; ++ch) {
            codes[ch] = fuzz_i16(p + 1 + 2 * ch);
        }
        FUZZ_REQUIRE(rfw_step(st, t, codes, closed, &out) == RFW_OK);
        fuzz_check_output(&out, closed, was_tripped);
    }
    FUZZ_REQUIRE(rfw_policy(t, out.obs, q, &action) == RFW_OK);
    FUZZ_REQUIRE(action >= 0 && action < RFW_N_ACT);
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    static rfw_tables_t t;
    static rfw_state_t st;
    const size_t n = size < sizeof t ? size : sizeof t;
    rfw_status_t s;
    memset(&t, 0, sizeof t);
    memcpy(&t, data, n);
    s = rfw_init(&st, &t);
    FUZZ_REQUIRE(s == RFW_OK || st.magic == 0u);
    if (s == RFW_OK) {
        fuzz_accepted(&st, &t, data + n, size - n);
    }
    if (s != RFW_E_CHECKSUM) { /* the checks before the checksum decided: the same again */
        return 0;
    }
    t.checksum = rfw_checksum(&t);
    s = rfw_init(&st, &t);
    FUZZ_REQUIRE(s != RFW_E_CHECKSUM && s != RFW_E_NULL);
    FUZZ_REQUIRE(s == RFW_OK || st.magic == 0u);
    if (s == RFW_OK) {
        fuzz_accepted(&st, &t, data + n, size - n);
    }
    return 0;
}
