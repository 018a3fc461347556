/* fuzz_unpack.c: libFuzzer target for every generated frame unpacker of gen/rfw_can.c.
 *
 * Input: byte 0 picks the message (modulo their number), the rest is the frame as received, of any
 * length (libFuzzer's buffer is exactly that long, so ASan sees any read past it). Each unpacker must
 * refuse a frame shorter than the message (-EINVAL) and accept any other; an accepted frame must
 * survive pack then unpack unchanged (the decoded signals are a fixed point). The list of messages,
 * unpackers.inc, is derived from gen/rfw_can.h at build time, so a message added to the DBC is
 * fuzzed without editing this file. */
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#include "fuzz_common.h"
#include "rfw_can.h"

#define X(name, NAME)                                                                                 \
    static void fuzz_##name(const uint8_t *frame, size_t size)                                        \
    {                                                                                                 \
        struct rfw_can_##name##_t a, b;                                                               \
        uint8_t packed[RFW_CAN_##NAME##_LENGTH];                                                      \
        int rc;                                                                                       \
        memset(&a, 0, sizeof a);                                                                      \
        memset(&b, 0, sizeof b);                                                                      \
        rc = rfw_can_##name##_unpack(&a, frame, size);                                                \
        FUZZ_REQUIRE((rc == 0) == (size >= RFW_CAN_##NAME##_LENGTH));                                 \
        FUZZ_REQUIRE(rc == 0 || rc == -EINVAL);                                                       \
        if (rc != 0) {                                                                                \
            return;                                                                                   \
        }                                                                                             \
        FUZZ_REQUIRE(rfw_can_##name##_pack(packed, &a, sizeof packed) == (int)sizeof packed);         \
        FUZZ_REQUIRE(rfw_can_##name##_unpack(&b, packed, sizeof packed) == 0);                        \
        FUZZ_REQUIRE(memcmp(&a, &b, sizeof a) == 0);                                                  \
    }
#include "unpackers.inc"
#undef X

typedef void (*fuzz_unpacker_t)(const uint8_t *frame, size_t size);

static const fuzz_unpacker_t unpackers[] = {
#define X(name, NAME) fuzz_##name,
#include "unpackers.inc"
#undef X
};

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    const size_t n = sizeof unpackers / sizeof unpackers[0];
    if (size < 1u) {
        return 0;
    }
    unpackers[data[0] % n](data + 1, size - 1u);
    return 0;
}
