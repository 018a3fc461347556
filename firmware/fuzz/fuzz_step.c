/* fuzz_step.c: libFuzzer target for rfw_prefill, rfw_step and rfw_run on arbitrary sample streams and
 * breaker inputs, after a valid rfw_init of real exported table sets.
 *
 * The table sets: the file named by the environment variable RFW_FUZZ_TABLES, the bytes of one
 * rfw_tables_t per relay, back to back (firmware/fuzz/run.py writes it from an export). Every set must
 * pass rfw_init, or the target stops before fuzzing.
 *
 * Input (little-endian):
 *   byte 0        mode: bit 0 clear = synthesized waveforms, set = raw codes
 *   byte 1        the relays stepped (bit r: table set r; none set: set 0), in rfw_run's order
 *   bytes 2..9    n0, the first sample's number (int64; rfw_prefill refuses |n0| > INT64_MAX / 2)
 *   bytes 10..15  the pre-fault cycle: per channel an amplitude byte (code amplitude 128 per unit)
 *   then blocks, until the input or FUZZ_MAX_SAMPLES ends, each starting with a byte whose bit 7
 *   picks rfw_step sample by sample (set) or one rfw_run call (clear, resumed after each trip) and
 *   whose bit k < 7 closes the breaker of the k-th relay stepped, then:
 *     synthesized: (length - 1) mod FUZZ_SYNTH_MAX_LEN, six amplitude bytes, the current's lag
 *                  (1/256 of a cycle): three-phase cosines, the same codes at every relay
 *     raw:         (length - 1) mod FUZZ_RAW_MAX_LEN, then length x relays x six int16 codes
 *                  (sample-major, as rfw_run takes them)
 * Every step's output must be in its documented range (fuzz_common.h), rfw_run must stop right after
 * the first sample with a trip, and after every block each relay's sliding DFT sums must equal the
 * sums of a fresh prefill of its ring. FUZZ_MAX_SAMPLES bounds an input's cost: the policy of every
 * sample dominates it. */
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fuzz_common.h"

#define FUZZ_MAX_RELAYS 7         /* one breaker bit each in a block's first byte */
#define FUZZ_MAX_SAMPLES 48       /* samples per input (three cycles at 16 a cycle) */
#define FUZZ_SYNTH_MAX_LEN 32     /* samples per synthesized block */
#define FUZZ_RAW_MAX_LEN 4        /* samples per raw block */
#define FUZZ_STEP_BIT 0x80u       /* a block's first byte: rfw_step sample by sample */
#define FUZZ_CODE_PER_AMP 128.0   /* ADC code amplitude per amplitude-byte unit (255 -> 32640) */
#define FUZZ_HEADER_BYTES 16
#define FUZZ_SYNTH_BLOCK_BYTES 9
#define FUZZ_PI 3.14159265358979323846

static rfw_tables_t fuzz_tables[FUZZ_MAX_RELAYS];
static uint32_t fuzz_n_relays;

int LLVMFuzzerInitialize(int *argc, char ***argv)
{
    const char *path = getenv("RFW_FUZZ_TABLES");
    FILE *f;
    size_t got;
    uint32_t r;
    rfw_state_t st;
    (void)argc;
    (void)argv;
    if (path == NULL) {
        fprintf(stderr, "fuzz_step: set RFW_FUZZ_TABLES to a file of rfw_tables_t table sets\n");
        exit(2);
    }
    f = fopen(path, "rb");
    if (f == NULL) {
        fprintf(stderr, "fuzz_step: cannot open RFW_FUZZ_TABLES %s\n", path);
        exit(2);
    }
    got = fread(fuzz_tables, 1, sizeof fuzz_tables, f);
    fclose(f);
    if (got == 0 || got % sizeof(rfw_tables_t) != 0) {
        fprintf(stderr, "fuzz_step: %s: %zu bytes, not a whole number of %zu-byte table sets (at most %d)\n",
                path, got, sizeof(rfw_tables_t), FUZZ_MAX_RELAYS);
        exit(2);
    }
    fuzz_n_relays = (uint32_t)(got / sizeof(rfw_tables_t));
    for (r = 0; r < fuzz_n_relays; ++r) {
        rfw_status_t s = rfw_init(&st, &fuzz_tables[r]);
        if (s != RFW_OK) {
            fprintf(stderr, "fuzz_step: %s: table set %u refused: %s\n", path, r, rfw_status_str(s));
            exit(2);
        }
    }
    return 0;
}

static int64_t fuzz_i64(const uint8_t *p)
{
    uint64_t v = 0;
    int i;
    for (i = 7; i >= 0; --i) {
        v = (v << 8) | p[i];
    }
    return (int64_t)v;
}

static int16_t fuzz_i16(const uint8_t *p)
{
    return (int16_t)(uint16_t)((uint16_t)p[0] | (uint16_t)((uint16_t)p[1] << 8));
}

/* Channel ch (i_a i_b i_c v_a v_b v_c) of three-phase cosines at sample n, N samples a cycle; the
 * currents lag the voltages by lag / 256 of a cycle. */
static int16_t fuzz_wave(const uint8_t amp[RFW_N_CH], uint8_t lag, int ch, int64_t n, uint32_t spc)
{
    const double cycle = (double)(n % (int64_t)spc) / (double)spc;
    const double shift = (double)(ch % 3) / 3.0 + (ch < 3 ? (double)lag / 256.0 : 0.0);
    return (int16_t)lrint(FUZZ_CODE_PER_AMP * amp[ch] * cos(2.0 * FUZZ_PI * (cycle - shift)));
}

/* The sliding sums equal the full sums of the ring: those of a prefill of the same cycle at a sample
 * number with the same ring slots (n mod N: the stream may have run past rfw_prefill's range). */
static void fuzz_check_dft(const rfw_state_t *st, const rfw_tables_t *t)
{
    int16_t cycle[RFW_MAX_SPC][RFW_N_CH];
    rfw_frontend_t fe = st->fe;
    const int64_t spc = (int64_t)st->fe.spc;
    const int64_t n_slot = ((st->fe.n % spc) + spc) % spc;
    int64_t j;
    int ch;
    for (j = 0; j < spc; ++j) {
        const int64_t idx = (n_slot + j) % spc; /* sample n - N + j */
        for (ch = 0; ch < RFW_N_CH; ++ch) {
            cycle[j][ch] = st->fe.ring[ch][idx];
        }
    }
    FUZZ_REQUIRE(rfw_frontend_prefill(&fe, t->k_ch, cycle, (uint32_t)spc, n_slot, NULL) == RFW_OK);
    FUZZ_REQUIRE(memcmp(fe.re, st->fe.re, sizeof fe.re) == 0);
    FUZZ_REQUIRE(memcmp(fe.im, st->fe.im, sizeof fe.im) == 0);
}

static rfw_state_t fuzz_st[FUZZ_MAX_RELAYS];
static int16_t fuzz_codes[FUZZ_MAX_SAMPLES * FUZZ_MAX_RELAYS * RFW_N_CH];

/* One block of len samples for the nr relays sel[]: rfw_step sample by sample or rfw_run. */
static void fuzz_block(const uint32_t sel[], uint32_t nr, uint32_t len, uint8_t head)
{
    rfw_state_t *st[FUZZ_MAX_RELAYS];
    const rfw_tables_t *t[FUZZ_MAX_RELAYS];
    int32_t closed[FUZZ_MAX_RELAYS];
    int32_t was_tripped[FUZZ_MAX_RELAYS];
    rfw_output_t out[FUZZ_MAX_RELAYS];
    uint32_t r, k, done = 0, n_run = 0;
    for (r = 0; r < nr; ++r) {
        st[r] = &fuzz_st[sel[r]];
        t[r] = &fuzz_tables[sel[r]];
        closed[r] = (head >> r) & 1;
    }
    if (head & FUZZ_STEP_BIT) {
        for (k = 0; k < len; ++k) {
            for (r = 0; r < nr; ++r) {
                was_tripped[r] = st[r]->cm.tripped;
                FUZZ_REQUIRE(rfw_step(st[r], t[r], fuzz_codes + ((size_t)k * nr + r) * RFW_N_CH, closed[r],
                                      &out[r]) == RFW_OK);
                fuzz_check_output(&out[r], closed[r], was_tripped[r]);
            }
        }
    }
    while (done < len && !(head & FUZZ_STEP_BIT)) {
        int any_trip = 0;
        for (r = 0; r < nr; ++r) {
            was_tripped[r] = st[r]->cm.tripped;
        }
        FUZZ_REQUIRE(rfw_run(st, t, nr, fuzz_codes + (size_t)done * nr * RFW_N_CH, len - done, closed, out,
                             &n_run) == RFW_OK);
        FUZZ_REQUIRE(n_run >= 1u && n_run <= len - done);
        for (r = 0; r < nr; ++r) {
            /* the last sample's outputs; the latch was set before it only where it was set before the block */
            fuzz_check_output(&out[r], closed[r],
                              was_tripped[r] || (n_run > 1u && out[r].tripped && !out[r].trip));
            FUZZ_REQUIRE(st[r]->cm.tripped == out[r].tripped && st[r]->cm.counter == out[r].counter);
            any_trip |= out[r].trip;
        }
        FUZZ_REQUIRE(any_trip || n_run == len - done); /* it stops right after a trip, only then */
        done += n_run;
    }
    for (r = 0; r < nr; ++r) {
        fuzz_check_dft(st[r], t[r]);
    }
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    int16_t pre[RFW_MAX_SPC][RFW_N_CH];
    uint32_t sel[FUZZ_MAX_RELAYS];
    uint32_t nr = 0, r, j, total = 0;
    size_t pos = FUZZ_HEADER_BYTES;
    int64_t n0, n;
    int raw;
    int ch;
    if (size < FUZZ_HEADER_BYTES) {
        return 0;
    }
    raw = data[0] & 1;
    for (r = 0; r < fuzz_n_relays; ++r) {
        if ((data[1] >> r) & 1) {
            sel[nr++] = r;
        }
    }
    if (nr == 0u) {
        sel[nr++] = 0u;
    }
    n0 = fuzz_i64(data + 2);
    for (r = 0; r < nr; ++r) {
        const rfw_tables_t *t = &fuzz_tables[sel[r]];
        const uint32_t spc = t->samples_per_cycle;
        rfw_state_t *st = &fuzz_st[sel[r]];
        rfw_status_t s;
        for (j = 0; j < spc; ++j) {
            for (ch = 0; ch < RFW_N_CH; ++ch) {
                pre[j][ch] = fuzz_wave(data + 10, 0, ch, n0 % (int64_t)spc + (int64_t)j, spc); /* n0 - N + j */
            }
        }
        FUZZ_REQUIRE(rfw_init(st, t) == RFW_OK);
        s = rfw_prefill(st, t, pre, spc, n0);
        if (n0 > INT64_MAX / 2 || n0 < INT64_MIN / 2) {
            FUZZ_REQUIRE(s == RFW_E_PARAM);
            return 0;
        }
        FUZZ_REQUIRE(s == RFW_OK);
        fuzz_check_dft(st, t);
    }
    n = n0;
    while (total < FUZZ_MAX_SAMPLES && pos + 2u <= size) {
        const uint8_t head = data[pos];
        uint32_t len, k;
        if (raw) {
            len = 1u + data[pos + 1] % FUZZ_RAW_MAX_LEN;
            pos += 2u;
            if (pos + (size_t)len * nr * RFW_N_CH * 2u > size) {
                break;
            }
            for (k = 0; k < len * nr * RFW_N_CH; ++k) {
                fuzz_codes[k] = fuzz_i16(data + pos + 2u * k);
            }
            pos += (size_t)len * nr * RFW_N_CH * 2u;
        } else {
            if (pos + FUZZ_SYNTH_BLOCK_BYTES > size) {
                break;
            }
            len = 1u + data[pos + 1] % FUZZ_SYNTH_MAX_LEN;
            for (k = 0; k < len; ++k) {
                for (r = 0; r < nr; ++r) {
                    for (ch = 0; ch < RFW_N_CH; ++ch) {
                        fuzz_codes[((size_t)k * nr + r) * RFW_N_CH + ch] = fuzz_wave(
                            data + pos + 2, data[pos + 8], ch, n + (int64_t)k, fuzz_tables[sel[r]].samples_per_cycle);
                    }
                }
            }
            pos += FUZZ_SYNTH_BLOCK_BYTES;
        }
        if (len > FUZZ_MAX_SAMPLES - total) {
            len = FUZZ_MAX_SAMPLES - total;
        }
        fuzz_block(sel, nr, len, head);
        total += len;
        n += len;
    }
    return 0;
}
