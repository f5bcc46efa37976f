/* The number type of the gait controller and the deviation filter.
 *
 * double by default: the test build, which agrees with the Python
 * definition (robot_kinds/asguard_gait.py, asguard_imu.py) bit for bit.
 * Define ASGUARD_REAL_FLOAT for a float build on a microcontroller with a
 * single-precision FPU (Cortex-M4F and the like): deviation_mm within
 * about 2e-5 relative, reference angles after 5000 steps within 2e-4
 * (README.md).  The CAN codec always uses double, so its bytes
 * stay bit-exact with cantools either way.
 */
#ifndef ASGUARD_REAL_H
#define ASGUARD_REAL_H

#include <math.h>

#ifdef ASGUARD_REAL_FLOAT
typedef float asguard_real;
#define ASGUARD_R(x) ((float)(x))
#define asguard_fmod fmodf
#define asguard_sqrt sqrtf
#define asguard_pow powf
#define asguard_copysign copysignf
#define asguard_rint rintf
#define asguard_fabs fabsf
#define asguard_isfinite(x) isfinite(x)
#else
typedef double asguard_real;
#define ASGUARD_R(x) ((double)(x))
#define asguard_fmod fmod
#define asguard_sqrt sqrt
#define asguard_pow pow
#define asguard_copysign copysign
#define asguard_rint rint
#define asguard_fabs fabs
#define asguard_isfinite(x) isfinite(x)
#endif

/* math.pi to the digits C needs to round it to the same double (C99 has no M_PI). */
#define ASGUARD_PI 3.14159265358979323846

#endif
