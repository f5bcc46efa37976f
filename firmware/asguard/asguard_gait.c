/* The AsGuard gait controller; see asguard_gait.h.  Every expression keeps the
 * Python definition's order of operations, so the double build gives its
 * results to the last bit. */
#include "asguard_gait.h"

/* Python's x % 1.0: the remainder takes the divisor's sign (CPython's float_rem),
 * so a negative angle wraps into [0, 1) as it does in GaitProfile. */
static asguard_real python_mod_one(asguard_real x)
{
    asguard_real remainder = asguard_fmod(x, ASGUARD_R(1.0));
    if (remainder != ASGUARD_R(0.0)) {
        if (remainder < ASGUARD_R(0.0)) {
            remainder += ASGUARD_R(1.0);
        }
    } else {
        remainder = asguard_copysign(ASGUARD_R(0.0), ASGUARD_R(1.0));
    }
    return remainder;
}

asguard_real asguard_speed_fraction(const asguard_profile *profile, asguard_real segment_position)
{
    const asguard_real x = python_mod_one(segment_position);
    asguard_real pa, wa, pb, wb, value;
    /* the two points sorted by angle, a tie by speed (Python's tuple order) */
    if (profile->phi_1 < profile->phi_2 || (profile->phi_1 == profile->phi_2 && profile->omega_1 <= profile->omega_2)) {
        pa = profile->phi_1; wa = profile->omega_1; pb = profile->phi_2; wb = profile->omega_2;
    } else {
        pa = profile->phi_2; wa = profile->omega_2; pb = profile->phi_1; wb = profile->omega_1;
    }
    if (pa == pb) { /* one point: a constant speed, the larger of the two */
        value = wb;
    } else if (pa <= x && x <= pb) {
        value = wa + (wb - wa) * (x - pa) / (pb - pa);
    } else { /* the wrap from the later point round to the earlier one of the next segment */
        const asguard_real span = ASGUARD_R(1.0) - (pb - pa);
        const asguard_real offset = python_mod_one(x - pb);
        value = wb + (wa - wb) * offset / span;
    }
    return ASGUARD_R(ASGUARD_OMEGA_FLOOR_FRACTION) > value ? ASGUARD_R(ASGUARD_OMEGA_FLOOR_FRACTION) : value;
}

asguard_profile asguard_gait_profile(const asguard_gait *gait)
{
    asguard_profile profile;
    profile.omega_1 = gait->params[ASGUARD_PARAM_OMEGA_1];
    profile.omega_2 = gait->params[ASGUARD_PARAM_OMEGA_2];
    profile.phi_1 = gait->params[ASGUARD_PARAM_PHI_1];
    profile.phi_2 = gait->params[ASGUARD_PARAM_PHI_2];
    return profile;
}

asguard_real asguard_wheel_speed(const asguard_gait *gait, asguard_real wheel_angle)
{
    const asguard_profile profile = asguard_gait_profile(gait);
    return gait->omega_max * asguard_speed_fraction(&profile, wheel_angle / ASGUARD_SEGMENT_RAD);
}

void asguard_reference_angles_init(asguard_reference_angles *reference, const asguard_gait *gait)
{
    reference->gait = *gait;
    reference->angles[ASGUARD_WHEEL_FL] = ASGUARD_R(0.0) * ASGUARD_SEGMENT_RAD;
    reference->angles[ASGUARD_WHEEL_FR] = gait->params[ASGUARD_PARAM_PHASE_FR] * ASGUARD_SEGMENT_RAD;
    reference->angles[ASGUARD_WHEEL_HL] = gait->params[ASGUARD_PARAM_PHASE_HL] * ASGUARD_SEGMENT_RAD;
    reference->angles[ASGUARD_WHEEL_HR] = gait->params[ASGUARD_PARAM_PHASE_HR] * ASGUARD_SEGMENT_RAD;
}

void asguard_reference_angles_step(asguard_reference_angles *reference, asguard_real dt,
                                   asguard_real speeds[ASGUARD_WHEEL_COUNT])
{
    int wheel;
    for (wheel = 0; wheel < ASGUARD_WHEEL_COUNT; ++wheel) {
        const asguard_real angle = reference->angles[wheel];
        const asguard_real half = angle + ASGUARD_R(0.5) * dt * asguard_wheel_speed(&reference->gait, angle);
        speeds[wheel] = asguard_wheel_speed(&reference->gait, half);
        reference->angles[wheel] = angle + dt * speeds[wheel];
    }
}

asguard_real asguard_contact_frequency_hz(const asguard_gait *gait)
{
    const asguard_real step = ASGUARD_SEGMENT_RAD / ASGUARD_R(ASGUARD_PROFILE_POINTS);
    asguard_real segment_seconds = ASGUARD_R(0.0);
    int i;
    for (i = 0; i < ASGUARD_PROFILE_POINTS; ++i) {
        segment_seconds += step / asguard_wheel_speed(gait, ((asguard_real)i + ASGUARD_R(0.5)) * step);
    }
    return ASGUARD_R(1.0) / segment_seconds;
}
