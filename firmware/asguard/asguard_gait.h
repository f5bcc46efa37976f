/* The AsGuard gait controller: seed Fig. 2.2 / eq. 2.2, as robot_kinds/asguard_gait.py defines it.
 *
 * The twin of GaitProfile.speed_fraction, Gait.wheel_speed, ReferenceAngles
 * and asguard_imu.contact_frequency_hz; tests/test_asguard_firmware.py holds
 * both to the same vectors and checks these constants against the Python
 * module, so change both or neither.
 */
#ifndef ASGUARD_GAIT_H
#define ASGUARD_GAIT_H

#include "asguard_real.h"

#define ASGUARD_LEGS_PER_WHEEL 5
/* gamma, one leg segment: the controller is defined over this angle (seed Table 1.1) */
#define ASGUARD_SEGMENT_RAD ASGUARD_R(2.0 * ASGUARD_PI / ASGUARD_LEGS_PER_WHEEL)
/* a wheel told 0 rad/s would stop for good; the profile's floor is 2 % of omega_max */
#define ASGUARD_OMEGA_FLOOR_FRACTION 0.02
/* midpoints used to time one leg segment (asguard_imu.PROFILE_POINTS) */
#define ASGUARD_PROFILE_POINTS 64

/* The seven gait parameters, in the order of GAIT_PARAMETERS and of the GAIT_PARAMS frame. */
#define ASGUARD_PARAM_OMEGA_1 0
#define ASGUARD_PARAM_OMEGA_2 1
#define ASGUARD_PARAM_PHI_1 2
#define ASGUARD_PARAM_PHI_2 3
#define ASGUARD_PARAM_PHASE_FR 4
#define ASGUARD_PARAM_PHASE_HL 5
#define ASGUARD_PARAM_PHASE_HR 6
#define ASGUARD_GAIT_PARAMETER_COUNT 7

/* The wheels, in the order of WHEELS; front-left is the phase reference (seed 2.1.5). */
#define ASGUARD_WHEEL_FL 0
#define ASGUARD_WHEEL_FR 1
#define ASGUARD_WHEEL_HL 2
#define ASGUARD_WHEEL_HR 3
#define ASGUARD_WHEEL_COUNT 4

/* The controller curve of seed Fig. 2.2: speed as a fraction of omega_max over one segment. */
typedef struct {
    asguard_real omega_1;
    asguard_real omega_2;
    asguard_real phi_1;
    asguard_real phi_2;
} asguard_profile;

/* A trial's gait: the seven parameters in [0, 1] and omega_max in rad/s. */
typedef struct {
    asguard_real params[ASGUARD_GAIT_PARAMETER_COUNT];
    asguard_real omega_max;
} asguard_gait;

/* The four reference angles (rad), integrated step by step. */
typedef struct {
    asguard_gait gait;
    asguard_real angles[ASGUARD_WHEEL_COUNT];
} asguard_reference_angles;

/* omega / omega_max at a position within the segment (fraction of a segment, any real: it wraps). */
asguard_real asguard_speed_fraction(const asguard_profile *profile, asguard_real segment_position);

/* The first four gait parameters as a profile. */
asguard_profile asguard_gait_profile(const asguard_gait *gait);

/* omega(phi) in rad/s at a wheel's reference angle (rad, any real). */
asguard_real asguard_wheel_speed(const asguard_gait *gait, asguard_real wheel_angle);

/* Each wheel's reference angle at t = 0: its relative phase times one segment. */
void asguard_reference_angles_init(asguard_reference_angles *reference, const asguard_gait *gait);

/* One midpoint (RK2) step of dt seconds; writes each wheel's commanded speed over the step (rad/s). */
void asguard_reference_angles_step(asguard_reference_angles *reference, asguard_real dt,
                                   asguard_real speeds[ASGUARD_WHEEL_COUNT]);

/* Leg contacts per second of one wheel: 1 / (time to turn one segment) under omega(phi). */
asguard_real asguard_contact_frequency_hz(const asguard_gait *gait);

#endif
