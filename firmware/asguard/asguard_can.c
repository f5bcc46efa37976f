/* The AsGuard CAN codec; see asguard_can.h. */
#include <math.h>
#include <string.h>

#include "asguard_can.h"

#define REJECT false
#define SATURATE true

typedef struct {
    unsigned start;  /* Intel (little-endian) start bit */
    unsigned length; /* bits */
    bool is_signed;  /* two's complement */
    double scale;    /* physical = raw * scale */
    double minimum;  /* physical range */
    double maximum;
    bool saturate;   /* out of range: clamp (SATURATE) or refuse (REJECT) */
} asguard_can_signal;

/* The signals of asguard.dbc, named MESSAGE__SIGNAL.  tests/test_asguard_firmware.py
 * compares every line with the DBC; keep one signal per line.
 *                                                               start len signed scale                  minimum   maximum       out of range */
static const asguard_can_signal TRIAL_START__TRIAL_ID =             {0, 32, false, 1.0,                   0.0,      4294967295.0, REJECT};
static const asguard_can_signal TRIAL_START__DURATION_MS =         {32, 16, false, 1.0,                   1.0,      65535.0,      REJECT};
static const asguard_can_signal TRIAL_START__FITNESS_MODE =        {48, 2,  false, 1.0,                   0.0,      1.0,          REJECT};
static const asguard_can_signal TRIAL_START__OMEGA_MAX =           {50, 14, false, 0.002,                 0.0,      32.766,       REJECT};
static const asguard_can_signal GAIT_PARAMS__OMEGA_1 =              {0, 9,  false, 0.0019569471624266144, 0.0,      1.0,          REJECT};
static const asguard_can_signal GAIT_PARAMS__OMEGA_2 =              {9, 9,  false, 0.0019569471624266144, 0.0,      1.0,          REJECT};
static const asguard_can_signal GAIT_PARAMS__PHI_1 =               {18, 9,  false, 0.0019569471624266144, 0.0,      1.0,          REJECT};
static const asguard_can_signal GAIT_PARAMS__PHI_2 =               {27, 9,  false, 0.0019569471624266144, 0.0,      1.0,          REJECT};
static const asguard_can_signal GAIT_PARAMS__PHASE_FR =            {36, 9,  false, 0.0019569471624266144, 0.0,      1.0,          REJECT};
static const asguard_can_signal GAIT_PARAMS__PHASE_HL =            {45, 9,  false, 0.0019569471624266144, 0.0,      1.0,          REJECT};
static const asguard_can_signal GAIT_PARAMS__PHASE_HR =            {54, 9,  false, 0.0019569471624266144, 0.0,      1.0,          REJECT};
static const asguard_can_signal TRIAL_ABORT__TRIAL_ID =             {0, 32, false, 1.0,                   0.0,      4294967295.0, REJECT};
static const asguard_can_signal TRIAL_RESULT__TRIAL_ID =            {0, 32, false, 1.0,                   0.0,      4294967295.0, REJECT};
static const asguard_can_signal TRIAL_RESULT__DISTANCE =           {32, 16, true,  0.002,                 -65.536,  65.534,       SATURATE};
static const asguard_can_signal TRIAL_RESULT__VERTICAL_DEVIATION = {48, 13, false, 0.01,                  0.0,      81.91,        SATURATE};
static const asguard_can_signal TRIAL_RESULT__STATUS =             {61, 3,  false, 1.0,                   0.0,      6.0,          REJECT};
static const asguard_can_signal IMU_TELEMETRY__TRIAL_ID_LOW =       {0, 16, false, 1.0,                   0.0,      65535.0,      REJECT};
static const asguard_can_signal IMU_TELEMETRY__SAMPLE_INDEX =      {16, 16, false, 1.0,                   0.0,      65535.0,      REJECT};
static const asguard_can_signal IMU_TELEMETRY__VERTICAL_ACCELERATION = {32, 16, true, 0.004,              -131.072, 131.068,      SATURATE};
static const asguard_can_signal IMU_TELEMETRY__ROLL_ANGLE =        {48, 16, true,  0.0001,                -3.2768,  3.2767,       SATURATE};
static const asguard_can_signal SIM_TRUTH__TRIAL_ID =               {0, 32, false, 1.0,                   0.0,      4294967295.0, REJECT};
static const asguard_can_signal SIM_TRUTH__COM_DEVIATION =         {32, 16, false, 0.01,                  0.0,      655.35,       SATURATE};
static const asguard_can_signal SIM_TRUTH__IMU_POINT_DEVIATION =   {48, 16, false, 0.01,                  0.0,      655.35,       SATURATE};
static const asguard_can_signal BOARD_STATUS__STATE =               {0, 3,  false, 1.0,                   0.0,      4.0,          REJECT};
static const asguard_can_signal BOARD_STATUS__FAULT_BITS =          {8, 8,  false, 1.0,                   0.0,      255.0,        REJECT};
static const asguard_can_signal BOARD_STATUS__BATTERY =            {16, 16, false, 0.001,                 0.0,      65.535,       SATURATE};
static const asguard_can_signal BOARD_STATUS__TRIAL_ID_LOW =       {32, 16, false, 1.0,                   0.0,      65535.0,      REJECT};
static const asguard_can_signal BOARD_STATUS__ELAPSED_MS =         {48, 16, false, 1.0,                   0.0,      65535.0,      SATURATE};

static const asguard_can_signal *const GAIT_SIGNALS[ASGUARD_CAN_GAIT_PARAMETERS] = {
    &GAIT_PARAMS__OMEGA_1, &GAIT_PARAMS__OMEGA_2, &GAIT_PARAMS__PHI_1, &GAIT_PARAMS__PHI_2,
    &GAIT_PARAMS__PHASE_FR, &GAIT_PARAMS__PHASE_HL, &GAIT_PARAMS__PHASE_HR,
};

static uint64_t mask_of(const asguard_can_signal *signal)
{
    return signal->length >= 64u ? ~(uint64_t)0 : (((uint64_t)1 << signal->length) - 1u);
}

/* raw = round(value / scale), half to even as Python's round() in cantools; out of range per the signal. */
static asguard_can_error put(uint64_t *frame, const asguard_can_signal *signal, double value)
{
    double raw;
    if (!isfinite(value)) {
        return ASGUARD_CAN_NOT_FINITE;
    }
    if (!(value >= signal->minimum && value <= signal->maximum)) {
        if (!signal->saturate) {
            return ASGUARD_CAN_OUT_OF_RANGE;
        }
        value = value < signal->minimum ? signal->minimum : signal->maximum;
    }
    raw = rint(value / signal->scale);
    *frame |= ((uint64_t)(int64_t)raw & mask_of(signal)) << signal->start;
    return ASGUARD_CAN_OK;
}

/* The raw value, sign-extended; false if outside the signal's range (a corrupt frame). */
static bool get_raw(uint64_t frame, const asguard_can_signal *signal, int64_t *raw)
{
    const uint64_t bits = (frame >> signal->start) & mask_of(signal);
    int64_t value = (int64_t)bits;
    if (signal->is_signed && ((bits >> (signal->length - 1u)) & 1u)) {
        value = (int64_t)bits - (int64_t)((uint64_t)1 << (signal->length - 1u)) * 2;
    }
    if ((double)value < rint(signal->minimum / signal->scale) || (double)value > rint(signal->maximum / signal->scale)) {
        return false;
    }
    *raw = value;
    return true;
}

static bool get(uint64_t frame, const asguard_can_signal *signal, double *value)
{
    int64_t raw;
    if (!get_raw(frame, signal, &raw)) {
        return false;
    }
    *value = (double)raw * signal->scale;
    return true;
}

static void store(uint64_t frame, uint8_t data[8])
{
    unsigned i;
    for (i = 0; i < 8u; ++i) {
        data[i] = (uint8_t)(frame >> (8u * i));
    }
}

static uint64_t load(const uint8_t data[8])
{
    uint64_t frame = 0;
    unsigned i;
    for (i = 0; i < 8u; ++i) {
        frame |= (uint64_t)data[i] << (8u * i);
    }
    return frame;
}

/* Pack helpers: stop at the first error and leave the bytes zero. */
#define PUT(signal, value)                                        \
    do {                                                          \
        const asguard_can_error put_error = put(&frame, &(signal), (double)(value)); \
        if (put_error != ASGUARD_CAN_OK) {                        \
            memset(data, 0, 8u);                                  \
            return put_error;                                     \
        }                                                         \
    } while (0)

asguard_can_error asguard_pack_trial_start(const asguard_trial_start *message, uint8_t data[8])
{
    uint64_t frame = 0;
    PUT(TRIAL_START__TRIAL_ID, message->trial_id);
    PUT(TRIAL_START__DURATION_MS, message->duration_ms);
    PUT(TRIAL_START__FITNESS_MODE, message->fitness_mode);
    PUT(TRIAL_START__OMEGA_MAX, message->omega_max);
    store(frame, data);
    return ASGUARD_CAN_OK;
}

asguard_can_error asguard_pack_gait_params(const asguard_gait_params *message, uint8_t data[8])
{
    uint64_t frame = 0;
    int i;
    for (i = 0; i < ASGUARD_CAN_GAIT_PARAMETERS; ++i) {
        PUT(*GAIT_SIGNALS[i], message->params[i]);
    }
    store(frame, data);
    return ASGUARD_CAN_OK;
}

asguard_can_error asguard_pack_trial_abort(const asguard_trial_abort *message, uint8_t data[8])
{
    uint64_t frame = 0;
    PUT(TRIAL_ABORT__TRIAL_ID, message->trial_id);
    store(frame, data);
    return ASGUARD_CAN_OK;
}

asguard_can_error asguard_pack_trial_result(const asguard_trial_result *message, uint8_t data[8])
{
    uint64_t frame = 0;
    PUT(TRIAL_RESULT__TRIAL_ID, message->trial_id);
    PUT(TRIAL_RESULT__DISTANCE, message->distance_m);
    PUT(TRIAL_RESULT__VERTICAL_DEVIATION, message->vertical_deviation_mm);
    PUT(TRIAL_RESULT__STATUS, message->status);
    store(frame, data);
    return ASGUARD_CAN_OK;
}

asguard_can_error asguard_pack_imu_telemetry(const asguard_imu_telemetry *message, uint8_t data[8])
{
    uint64_t frame = 0;
    PUT(IMU_TELEMETRY__TRIAL_ID_LOW, message->trial_id_low);
    PUT(IMU_TELEMETRY__SAMPLE_INDEX, message->sample_index);
    PUT(IMU_TELEMETRY__VERTICAL_ACCELERATION, message->vertical_acceleration);
    PUT(IMU_TELEMETRY__ROLL_ANGLE, message->roll_angle);
    store(frame, data);
    return ASGUARD_CAN_OK;
}

asguard_can_error asguard_pack_board_status(const asguard_board_status *message, uint8_t data[8])
{
    uint64_t frame = 0;
    PUT(BOARD_STATUS__STATE, message->state);
    PUT(BOARD_STATUS__FAULT_BITS, message->fault_bits);
    PUT(BOARD_STATUS__BATTERY, message->battery_v);
    PUT(BOARD_STATUS__TRIAL_ID_LOW, message->trial_id_low);
    PUT(BOARD_STATUS__ELAPSED_MS, message->elapsed_ms);
    store(frame, data);
    return ASGUARD_CAN_OK;
}

asguard_can_error asguard_pack_sim_truth(const asguard_sim_truth *message, uint8_t data[8])
{
    uint64_t frame = 0;
    PUT(SIM_TRUTH__TRIAL_ID, message->trial_id);
    PUT(SIM_TRUTH__COM_DEVIATION, message->com_deviation_mm);
    PUT(SIM_TRUTH__IMU_POINT_DEVIATION, message->imu_point_deviation_mm);
    store(frame, data);
    return ASGUARD_CAN_OK;
}

/* Unpack helpers: a raw value outside its range makes the whole frame corrupt. */
#define GET_REAL(signal, target)                   \
    do {                                           \
        if (!get(frame, &(signal), &(target))) {   \
            return ASGUARD_CAN_CORRUPT;            \
        }                                          \
    } while (0)
#define GET_INTEGER(signal, target, type)              \
    do {                                               \
        int64_t raw_value;                             \
        if (!get_raw(frame, &(signal), &raw_value)) {  \
            return ASGUARD_CAN_CORRUPT;                \
        }                                              \
        (target) = (type)raw_value;                    \
    } while (0)

static asguard_can_error unpack_trial_start(uint64_t frame, asguard_trial_start *message)
{
    GET_INTEGER(TRIAL_START__TRIAL_ID, message->trial_id, uint32_t);
    GET_INTEGER(TRIAL_START__DURATION_MS, message->duration_ms, uint16_t);
    GET_INTEGER(TRIAL_START__FITNESS_MODE, message->fitness_mode, uint8_t);
    GET_REAL(TRIAL_START__OMEGA_MAX, message->omega_max);
    return ASGUARD_CAN_OK;
}

static asguard_can_error unpack_gait_params(uint64_t frame, asguard_gait_params *message)
{
    int i;
    for (i = 0; i < ASGUARD_CAN_GAIT_PARAMETERS; ++i) {
        GET_REAL(*GAIT_SIGNALS[i], message->params[i]);
    }
    return ASGUARD_CAN_OK;
}

static asguard_can_error unpack_trial_abort(uint64_t frame, asguard_trial_abort *message)
{
    GET_INTEGER(TRIAL_ABORT__TRIAL_ID, message->trial_id, uint32_t);
    return ASGUARD_CAN_OK;
}

static asguard_can_error unpack_trial_result(uint64_t frame, asguard_trial_result *message)
{
    GET_INTEGER(TRIAL_RESULT__TRIAL_ID, message->trial_id, uint32_t);
    GET_REAL(TRIAL_RESULT__DISTANCE, message->distance_m);
    GET_REAL(TRIAL_RESULT__VERTICAL_DEVIATION, message->vertical_deviation_mm);
    GET_INTEGER(TRIAL_RESULT__STATUS, message->status, uint8_t);
    return ASGUARD_CAN_OK;
}

static asguard_can_error unpack_imu_telemetry(uint64_t frame, asguard_imu_telemetry *message)
{
    GET_INTEGER(IMU_TELEMETRY__TRIAL_ID_LOW, message->trial_id_low, uint16_t);
    GET_INTEGER(IMU_TELEMETRY__SAMPLE_INDEX, message->sample_index, uint16_t);
    GET_REAL(IMU_TELEMETRY__VERTICAL_ACCELERATION, message->vertical_acceleration);
    GET_REAL(IMU_TELEMETRY__ROLL_ANGLE, message->roll_angle);
    return ASGUARD_CAN_OK;
}

static asguard_can_error unpack_board_status(uint64_t frame, asguard_board_status *message)
{
    GET_INTEGER(BOARD_STATUS__STATE, message->state, uint8_t);
    GET_INTEGER(BOARD_STATUS__FAULT_BITS, message->fault_bits, uint8_t);
    GET_REAL(BOARD_STATUS__BATTERY, message->battery_v);
    GET_INTEGER(BOARD_STATUS__TRIAL_ID_LOW, message->trial_id_low, uint16_t);
    GET_INTEGER(BOARD_STATUS__ELAPSED_MS, message->elapsed_ms, uint32_t);
    return ASGUARD_CAN_OK;
}

static asguard_can_error unpack_sim_truth(uint64_t frame, asguard_sim_truth *message)
{
    GET_INTEGER(SIM_TRUTH__TRIAL_ID, message->trial_id, uint32_t);
    GET_REAL(SIM_TRUTH__COM_DEVIATION, message->com_deviation_mm);
    GET_REAL(SIM_TRUTH__IMU_POINT_DEVIATION, message->imu_point_deviation_mm);
    return ASGUARD_CAN_OK;
}

asguard_can_error asguard_can_unpack(uint32_t id, const uint8_t *data, uint8_t dlc, asguard_can_message *message)
{
    uint64_t frame;
    switch (id) {
    case ASGUARD_CAN_ID_TRIAL_START:
    case ASGUARD_CAN_ID_GAIT_PARAMS:
    case ASGUARD_CAN_ID_TRIAL_ABORT:
    case ASGUARD_CAN_ID_TRIAL_RESULT:
    case ASGUARD_CAN_ID_IMU_TELEMETRY:
    case ASGUARD_CAN_ID_BOARD_STATUS:
    case ASGUARD_CAN_ID_SIM_TRUTH:
        break;
    default:
        return ASGUARD_CAN_UNKNOWN_ID;
    }
    if (dlc != ASGUARD_CAN_DLC) {
        return ASGUARD_CAN_WRONG_DLC;
    }
    frame = load(data);
    message->id = id;
    switch (id) {
    case ASGUARD_CAN_ID_TRIAL_START:
        return unpack_trial_start(frame, &message->as.trial_start);
    case ASGUARD_CAN_ID_GAIT_PARAMS:
        return unpack_gait_params(frame, &message->as.gait_params);
    case ASGUARD_CAN_ID_TRIAL_ABORT:
        return unpack_trial_abort(frame, &message->as.trial_abort);
    case ASGUARD_CAN_ID_TRIAL_RESULT:
        return unpack_trial_result(frame, &message->as.trial_result);
    case ASGUARD_CAN_ID_IMU_TELEMETRY:
        return unpack_imu_telemetry(frame, &message->as.imu_telemetry);
    case ASGUARD_CAN_ID_SIM_TRUTH:
        return unpack_sim_truth(frame, &message->as.sim_truth);
    default:
        return unpack_board_status(frame, &message->as.board_status);
    }
}

const char *asguard_can_error_name(asguard_can_error error)
{
    switch (error) {
    case ASGUARD_CAN_OK:
        return "ok";
    case ASGUARD_CAN_OUT_OF_RANGE:
        return "out_of_range";
    case ASGUARD_CAN_NOT_FINITE:
        return "not_finite";
    case ASGUARD_CAN_UNKNOWN_ID:
        return "unknown_id";
    case ASGUARD_CAN_WRONG_DLC:
        return "wrong_dlc";
    case ASGUARD_CAN_CORRUPT:
        return "corrupt";
    }
    return "unknown_error";
}
