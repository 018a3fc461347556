/* rfw_internal.h: declarations shared by the firmware's translation units (not public API). */
#ifndef RFW_INTERNAL_H
#define RFW_INTERNAL_H

#include <stddef.h>
#include <stdint.h>

#include "rfw.h"

typedef struct {
    uint32_t n;
    int32_t cos_q14[RFW_MAX_SPC];
    int32_t sin_q14[RFW_MAX_SPC];
} rfw_coeffs_t;

/* Coefficient set for N, or NULL if N is not supported (rfw_coeffs.c, generated). */
const rfw_coeffs_t *rfw_coeffs_for(uint32_t n);

/* Cheap table checks shared by rfw_init and the policy entry points (no checksum). */
rfw_status_t rfw_check_tables_light(const rfw_tables_t *t);

/* Policy core without argument checks (rfw_policy.c). */
void rfw_policy_core(const rfw_tables_t *t, const float obs[RFW_N_OBS], float q[RFW_N_ACT],
                     int32_t *action);

#endif /* RFW_INTERNAL_H */
