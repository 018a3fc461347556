/* firmware_driver.c: benchmark driver of the relay firmware (benchmarks/firmware.py).
 *
 * Links against firmware/build/librfw.a with a generated table set (rfw_tables_BENCH.c/.h) and a
 * generated sample stream (bench_stream.h: BENCH_EPISODES episodes of BENCH_STEPS samples, each with
 * its pre-fault cycle and the reported breaker status). Per episode: rfw_prefill, then one rfw_step
 * per sample. Prints one line per episode, "E <actions as letters a..k> <counters as digits> <trips>
 * <sum of the float32 Q-values' bit patterns as unsigned integers>", so that the caller can check the run against the Python binding bit for bit. Run under
 * valgrind --tool=callgrind, rfw_step's inclusive cost per call is the cost of one relay step.
 */
#include <stdio.h>
#include <string.h>

#include "rfw.h"
#include "rfw_tables_BENCH.h"
#include "bench_stream.h"

int main(void)
{
    static char acts[BENCH_STEPS + 1];
    static char ctrs[BENCH_STEPS + 1];
    const rfw_tables_t *t = rfw_tables_BENCH();
    rfw_state_t st;
    rfw_output_t out;
    rfw_status_t s;
    unsigned e, n;
    int i;

    s = rfw_init(&st, t);
    if (s != RFW_OK) {
        fprintf(stderr, "rfw_init: %s\n", rfw_status_str(s));
        return 1;
    }
    for (e = 0; e < BENCH_EPISODES; ++e) {
        unsigned long long qsum = 0;
        int trips = 0;
        s = rfw_prefill(&st, t, bench_prefill[e], BENCH_SPC, 0);
        if (s != RFW_OK) {
            fprintf(stderr, "rfw_prefill: %s\n", rfw_status_str(s));
            return 2;
        }
        for (n = 0; n < BENCH_STEPS; ++n) {
            s = rfw_step(&st, t, bench_codes[e][n], bench_closed[e][n], &out);
            if (s != RFW_OK) {
                fprintf(stderr, "rfw_step: %s\n", rfw_status_str(s));
                return 3;
            }
            acts[n] = (char)('a' + out.action);
            ctrs[n] = (char)('0' + out.counter);
            trips += out.trip;
            for (i = 0; i < RFW_N_ACT; ++i) {
                uint32_t bits;
                memcpy(&bits, &out.q[i], sizeof bits);
                qsum += bits;
            }
        }
        acts[BENCH_STEPS] = '\0';
        ctrs[BENCH_STEPS] = '\0';
        printf("E %s %s %d %llu\n", acts, ctrs, trips, qsum);
    }
    return 0;
}
