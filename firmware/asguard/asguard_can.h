/* The AsGuard CAN contract on the board: pack and unpack every frame of asguard.dbc.
 *
 * asguard.dbc is the definition; this codec is held to it bit for bit by
 * tests/test_asguard_firmware.py (the signal table in asguard_can.c is
 * compared with the DBC, and packed bytes with cantools').  500 kbit/s,
 * standard 11-bit ids, Intel byte order, 8 data bytes in every frame.
 *
 * Values are physical (SI, or as named); raw = round-half-even(value / scale).
 * Out of range: the PC's commands are rejected (ASGUARD_CAN_OUT_OF_RANGE),
 * the board's measurements saturate at the range (DBC attribute EvohilSaturating),
 * NaN and infinity are never packed.
 * Unpacking rejects a raw value outside its range (ASGUARD_CAN_CORRUPT).
 * The codec computes in double in every build, so the bytes never change.
 */
#ifndef ASGUARD_CAN_H
#define ASGUARD_CAN_H

#include <stdbool.h>
#include <stdint.h>

#define ASGUARD_CAN_BITRATE 500000UL
#define ASGUARD_CAN_DLC 8u

#define ASGUARD_CAN_ID_TRIAL_START 0x100u   /* EVOHIL -> ASGUARD */
#define ASGUARD_CAN_ID_GAIT_PARAMS 0x101u   /* EVOHIL -> ASGUARD */
#define ASGUARD_CAN_ID_TRIAL_ABORT 0x102u   /* EVOHIL -> ASGUARD */
#define ASGUARD_CAN_ID_TRIAL_RESULT 0x200u  /* ASGUARD -> EVOHIL, one per TRIAL_START */
#define ASGUARD_CAN_ID_IMU_TELEMETRY 0x201u /* ASGUARD -> EVOHIL, 250 Hz while running, optional */
#define ASGUARD_CAN_ID_SIM_TRUTH 0x2F0u     /* ASGUARD -> EVOHIL, simulators only: never sent by a real board */
#define ASGUARD_CAN_ID_BOARD_STATUS 0x300u  /* ASGUARD -> EVOHIL, 10 Hz heartbeat */

#define ASGUARD_TELEMETRY_PERIOD_MS 4u
#define ASGUARD_STATUS_PERIOD_MS 100u

/* Value tables of the DBC (VAL_). */
#define ASGUARD_FITNESS_MODE_DISTANCE 0u
#define ASGUARD_FITNESS_MODE_VERTICAL 1u

#define ASGUARD_TRIAL_STATUS_OK 0u
#define ASGUARD_TRIAL_STATUS_TIMEOUT 1u
#define ASGUARD_TRIAL_STATUS_FALLEN 2u
#define ASGUARD_TRIAL_STATUS_MOTOR_FAULT 3u
#define ASGUARD_TRIAL_STATUS_ABORTED 4u
#define ASGUARD_TRIAL_STATUS_NO_GAIT 5u
#define ASGUARD_TRIAL_STATUS_BAD_REQUEST 6u

#define ASGUARD_BOARD_STATE_IDLE 0u
#define ASGUARD_BOARD_STATE_POSITIONING 1u
#define ASGUARD_BOARD_STATE_RUNNING 2u
#define ASGUARD_BOARD_STATE_DONE 3u
#define ASGUARD_BOARD_STATE_FAULT 4u

#define ASGUARD_FAULT_MOTOR_FL 0x01u
#define ASGUARD_FAULT_MOTOR_FR 0x02u
#define ASGUARD_FAULT_MOTOR_HL 0x04u
#define ASGUARD_FAULT_MOTOR_HR 0x08u
#define ASGUARD_FAULT_IMU 0x10u
#define ASGUARD_FAULT_LOW_BATTERY 0x20u
#define ASGUARD_FAULT_CAN_RX_OVERFLOW 0x40u
#define ASGUARD_FAULT_EMERGENCY_STOP 0x80u

#define ASGUARD_CAN_GAIT_PARAMETERS 7

typedef enum {
    ASGUARD_CAN_OK = 0,
    ASGUARD_CAN_OUT_OF_RANGE, /* pack: a value the DBC does not allow for a command */
    ASGUARD_CAN_NOT_FINITE,   /* pack: NaN or infinity, never packed, not even where values saturate */
    ASGUARD_CAN_UNKNOWN_ID,   /* unpack: not a frame of this contract */
    ASGUARD_CAN_WRONG_DLC,    /* unpack: not 8 data bytes */
    ASGUARD_CAN_CORRUPT       /* unpack: a raw value outside its range or value table */
} asguard_can_error;

typedef struct {
    uint32_t trial_id;
    uint16_t duration_ms; /* 1..65535 */
    uint8_t fitness_mode; /* ASGUARD_FITNESS_MODE_* */
    double omega_max;     /* rad/s, 0..32.766 */
} asguard_trial_start;

typedef struct {
    double params[ASGUARD_CAN_GAIT_PARAMETERS]; /* [0, 1], order of asguard_gait.h's ASGUARD_PARAM_* */
} asguard_gait_params;

typedef struct {
    uint32_t trial_id;
} asguard_trial_abort;

typedef struct {
    uint32_t trial_id;
    double distance_m;            /* saturates at -65.536..65.534 */
    double vertical_deviation_mm; /* saturates at 0..81.91 */
    uint8_t status;               /* ASGUARD_TRIAL_STATUS_* */
} asguard_trial_result;

typedef struct {
    uint16_t trial_id_low;
    uint16_t sample_index;        /* time = sample_index / 250 Hz */
    double vertical_acceleration; /* m/s^2, world frame, gravity removed; saturates at -131.072 / +131.068 */
    double roll_angle;            /* rad, passive roll joint; saturates at +-3.2767 */
} asguard_imu_telemetry;

typedef struct {
    uint8_t state;        /* ASGUARD_BOARD_STATE_* */
    uint8_t fault_bits;   /* ASGUARD_FAULT_* */
    double battery_v;     /* saturates at 0..65.535 */
    uint16_t trial_id_low;
    uint32_t elapsed_ms;  /* saturates at 65535 */
} asguard_board_status;

/* Only a simulated board knows the truth; the codec has it so a simulator in C speaks the whole DBC. */
typedef struct {
    uint32_t trial_id;
    double com_deviation_mm;       /* ground truth, whole-robot COM; saturates at 0..655.35 */
    double imu_point_deviation_mm; /* ground truth at the IMU's mounting point; saturates at 0..655.35 */
} asguard_sim_truth;

/* A decoded frame: id says which member is valid. */
typedef struct {
    uint32_t id;
    union {
        asguard_trial_start trial_start;
        asguard_gait_params gait_params;
        asguard_trial_abort trial_abort;
        asguard_trial_result trial_result;
        asguard_imu_telemetry imu_telemetry;
        asguard_board_status board_status;
        asguard_sim_truth sim_truth;
    } as;
} asguard_can_message;

/* Pack into 8 data bytes.  On an error data is left all zero. */
asguard_can_error asguard_pack_trial_start(const asguard_trial_start *message, uint8_t data[8]);
asguard_can_error asguard_pack_gait_params(const asguard_gait_params *message, uint8_t data[8]);
asguard_can_error asguard_pack_trial_abort(const asguard_trial_abort *message, uint8_t data[8]);
asguard_can_error asguard_pack_trial_result(const asguard_trial_result *message, uint8_t data[8]);
asguard_can_error asguard_pack_imu_telemetry(const asguard_imu_telemetry *message, uint8_t data[8]);
asguard_can_error asguard_pack_board_status(const asguard_board_status *message, uint8_t data[8]);
asguard_can_error asguard_pack_sim_truth(const asguard_sim_truth *message, uint8_t data[8]);

/* Unpack a received frame of any id of the contract.  id is the 11-bit id of a standard
 * data frame: let the CAN driver drop extended, remote and error frames first. */
asguard_can_error asguard_can_unpack(uint32_t id, const uint8_t *data, uint8_t dlc, asguard_can_message *message);

/* A short name of an error, for logs. */
const char *asguard_can_error_name(asguard_can_error error);

#endif
