/* Vertical COM deviation (seed eq. 2.5) from the IMU's vertical acceleration, causally, on the board.
 *
 * The twin of robot_kinds/asguard_imu.py (VerticalDeviationFilter): high-pass
 * -> integrate -> high-pass -> integrate -> high-pass, each high-pass first
 * order at ASGUARD_CUTOFF_FRACTION x the leg-contact frequency, the result
 * divided by the chain's gain at that frequency; the first
 * ASGUARD_SETTLE_SECONDS are dropped; heights are kept every 10 ms in a fixed
 * buffer whose neighbours merge when it fills.  tests/test_asguard_firmware.py
 * holds both to the same vectors; change both or neither.
 *
 * Memory: one asguard_deviation_filter is ASGUARD_BUFFER_SAMPLES reals plus
 * about 100 bytes (16.5 KB as double, 8.3 KB as float); no heap.
 */
#ifndef ASGUARD_IMU_DEVIATION_H
#define ASGUARD_IMU_DEVIATION_H

#include <stdbool.h>
#include <stdint.h>

#include "asguard_real.h"

#define ASGUARD_CUTOFF_FRACTION 0.25 /* of the leg-contact frequency */
#define ASGUARD_SETTLE_SECONDS 1.0
#define ASGUARD_RECORD_PERIOD_S 0.010 /* the seed's iteration (2.2.2): eq. 2.5 sums over these */
#define ASGUARD_BUFFER_SAMPLES 2048    /* 20 s at 10 ms before the first merge */

/* First-order RC high-pass, y[n] = a (y[n-1] + x[n] - x[n-1]). */
typedef struct {
    asguard_real a;
    asguard_real x;
    asguard_real y;
} asguard_high_pass;

/* Trapezoidal integration. */
typedef struct {
    asguard_real dt;
    asguard_real x;
    asguard_real total;
} asguard_integrator;

typedef struct {
    asguard_high_pass high_pass[3];
    asguard_integrator integrator[2];
    asguard_real gain;
    uint32_t settle_samples;
    uint32_t record_every;
    uint32_t seen;
    uint32_t merge;          /* stored samples each stand for this many recorded ones */
    uint32_t pending_count;
    asguard_real pending;
    uint32_t buffer_length;
    asguard_real buffer[ASGUARD_BUFFER_SAMPLES];
} asguard_deviation_filter;

/* |H| of the three high-pass stages at a frequency (the integrators cancel the double derivative). */
asguard_real asguard_chain_gain(asguard_real frequency_hz, asguard_real cutoff_hz);

/* Start a trial's filter; false (and nothing set up) unless the IMU samples at >= 100 Hz and contact_hz > 0. */
bool asguard_deviation_filter_init(asguard_deviation_filter *filter, asguard_real sample_rate_hz, asguard_real contact_hz);

/* One sample in (m/s^2, world frame, gravity removed); returns the filtered height (m) at this sample. */
asguard_real asguard_deviation_filter_add(asguard_deviation_filter *filter, asguard_real vertical_acceleration);

/* Seed eq. 2.5 as the kind reports it: mean |z_mean - z_i| over the kept samples, in mm. */
asguard_real asguard_deviation_mm(const asguard_deviation_filter *filter);

/* Eq. 2.5 over heights in metres (0 for none). */
asguard_real asguard_mean_absolute_deviation_mm(const asguard_real *heights_m, uint32_t count);

#endif
