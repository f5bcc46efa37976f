/* The causal IMU deviation filter; see imu_deviation.h.  Every expression keeps
 * the order of operations of robot_kinds/asguard_imu.py, so the double build
 * gives its results to the last bit (sums run left to right, as CPython 3.11's
 * sum() does). */
#include "imu_deviation.h"

static void high_pass_init(asguard_high_pass *stage, asguard_real cutoff_hz, asguard_real dt)
{
    const asguard_real rc = ASGUARD_R(1.0) / (ASGUARD_R(2.0) * ASGUARD_R(ASGUARD_PI) * cutoff_hz);
    stage->a = rc / (rc + dt);
    stage->x = ASGUARD_R(0.0);
    stage->y = ASGUARD_R(0.0);
}

static asguard_real high_pass(asguard_high_pass *stage, asguard_real x)
{
    stage->y = stage->a * (stage->y + x - stage->x);
    stage->x = x;
    return stage->y;
}

static void integrator_init(asguard_integrator *stage, asguard_real dt)
{
    stage->dt = dt;
    stage->x = ASGUARD_R(0.0);
    stage->total = ASGUARD_R(0.0);
}

static asguard_real integrate(asguard_integrator *stage, asguard_real x)
{
    stage->total += ASGUARD_R(0.5) * stage->dt * (x + stage->x);
    stage->x = x;
    return stage->total;
}

asguard_real asguard_chain_gain(asguard_real frequency_hz, asguard_real cutoff_hz)
{
    const asguard_real ratio = frequency_hz / cutoff_hz;
    return asguard_pow(ratio / asguard_sqrt(ASGUARD_R(1.0) + ratio * ratio), ASGUARD_R(3.0));
}

bool asguard_deviation_filter_init(asguard_deviation_filter *filter, asguard_real sample_rate_hz, asguard_real contact_hz)
{
    asguard_real dt, cutoff, record_every;
    int stage;
    if (!(sample_rate_hz >= ASGUARD_R(1.0) / ASGUARD_R(ASGUARD_RECORD_PERIOD_S) && asguard_isfinite(sample_rate_hz))) {
        return false;
    }
    if (!(contact_hz > ASGUARD_R(0.0) && asguard_isfinite(contact_hz))) {
        return false;
    }
    dt = ASGUARD_R(1.0) / sample_rate_hz;
    cutoff = ASGUARD_R(ASGUARD_CUTOFF_FRACTION) * contact_hz;
    for (stage = 0; stage < 3; ++stage) {
        high_pass_init(&filter->high_pass[stage], cutoff, dt);
    }
    integrator_init(&filter->integrator[0], dt);
    integrator_init(&filter->integrator[1], dt);
    filter->gain = asguard_chain_gain(contact_hz, cutoff);
    /* Python's round() is round-half-even, as rint() in the default rounding mode */
    filter->settle_samples = (uint32_t)asguard_rint(ASGUARD_R(ASGUARD_SETTLE_SECONDS) * sample_rate_hz);
    record_every = asguard_rint(ASGUARD_R(ASGUARD_RECORD_PERIOD_S) * sample_rate_hz);
    filter->record_every = record_every < ASGUARD_R(1.0) ? 1u : (uint32_t)record_every;
    filter->seen = 0;
    filter->merge = 1;
    filter->pending = ASGUARD_R(0.0);
    filter->pending_count = 0;
    filter->buffer_length = 0;
    return true;
}

static void record(asguard_deviation_filter *filter, asguard_real height)
{
    uint32_t i;
    filter->pending += height;
    filter->pending_count += 1;
    if (filter->pending_count < filter->merge) {
        return;
    }
    filter->buffer[filter->buffer_length++] = filter->pending / (asguard_real)filter->pending_count;
    filter->pending = ASGUARD_R(0.0);
    filter->pending_count = 0;
    if (filter->buffer_length == ASGUARD_BUFFER_SAMPLES) { /* full: merge neighbours, halve the rate */
        for (i = 0; i < ASGUARD_BUFFER_SAMPLES / 2; ++i) {
            filter->buffer[i] = (filter->buffer[2 * i] + filter->buffer[2 * i + 1]) / ASGUARD_R(2.0);
        }
        filter->buffer_length = ASGUARD_BUFFER_SAMPLES / 2;
        filter->merge *= 2;
    }
}

asguard_real asguard_deviation_filter_add(asguard_deviation_filter *filter, asguard_real vertical_acceleration)
{
    asguard_real value = vertical_acceleration, height;
    /* the chain's order: high-pass, integrate, high-pass, integrate, high-pass */
    value = high_pass(&filter->high_pass[0], value);
    value = integrate(&filter->integrator[0], value);
    value = high_pass(&filter->high_pass[1], value);
    value = integrate(&filter->integrator[1], value);
    value = high_pass(&filter->high_pass[2], value);
    height = value / filter->gain;
    filter->seen += 1;
    if (filter->seen > filter->settle_samples && (filter->seen - filter->settle_samples) % filter->record_every == 0) {
        record(filter, height);
    }
    return height;
}

asguard_real asguard_deviation_mm(const asguard_deviation_filter *filter)
{
    return asguard_mean_absolute_deviation_mm(filter->buffer, filter->buffer_length);
}

asguard_real asguard_mean_absolute_deviation_mm(const asguard_real *heights_m, uint32_t count)
{
    asguard_real sum = ASGUARD_R(0.0), mean, absolute = ASGUARD_R(0.0);
    uint32_t i;
    if (count == 0) {
        return ASGUARD_R(0.0);
    }
    for (i = 0; i < count; ++i) {
        sum += heights_m[i];
    }
    mean = sum / (asguard_real)count;
    for (i = 0; i < count; ++i) {
        absolute += asguard_fabs(mean - heights_m[i]);
    }
    return ASGUARD_R(1000.0) * absolute / (asguard_real)count;
}
