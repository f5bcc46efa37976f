/* Test-vector harness: reads commands from stdin, prints one result line per command.
 *
 * tests/asguard_vectors.py writes the commands and the results the Python
 * definition gives; tests/test_asguard_firmware.py compares the two.  A port
 * to a new target can run the same file (see README.md).  Numbers in and out
 * are decimal text; doubles are printed with 17 significant digits, so they
 * read back bit for bit.  Tokens are separated by any white space:
 *
 *   constants                            -> constants NAME=VALUE ... (every #define the tests check)
 *   speed O1 O2 P1 P2 X                  -> speed FRACTION
 *   contact P1..P7 OMEGA_MAX             -> contact HZ
 *   angles P1..P7 OMEGA_MAX DT STEPS     -> angles A_FL A_FR A_HL A_HR S_FL S_FR S_HL S_HR
 *   gain F CUTOFF                        -> gain G
 *   filter RATE CONTACT_HZ N X1..XN      -> filter DEVIATION_MM BUFFER_LENGTH MERGE LAST_HEIGHT | filter rejected
 *   pack_trial_start ID DURATION_MS MODE OMEGA_MAX
 *   pack_gait P1..P7
 *   pack_abort ID
 *   pack_result ID DISTANCE DEVIATION STATUS
 *   pack_telemetry ID_LOW INDEX ACCELERATION ROLL
 *   pack_status STATE FAULTS BATTERY ID_LOW ELAPSED_MS
 *   pack_sim_truth ID COM_DEVIATION IMU_POINT_DEVIATION
 *                                        -> pack HEX16 | pack error NAME
 *   unpack ID DLC HEX|-                  -> unpack NAME FIELD... (struct order) | unpack error NAME
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "asguard_can.h"
#include "asguard_gait.h"
#include "imu_deviation.h"

/* The compiled value of every constant the Python side must agree with. */
#define CONSTANT(name) printf(" %s=%.17g", #name, (double)(name))

static void run_constants(void)
{
    printf("constants");
    CONSTANT(ASGUARD_LEGS_PER_WHEEL);
    CONSTANT(ASGUARD_SEGMENT_RAD);
    CONSTANT(ASGUARD_OMEGA_FLOOR_FRACTION);
    CONSTANT(ASGUARD_PROFILE_POINTS);
    CONSTANT(ASGUARD_GAIT_PARAMETER_COUNT);
    CONSTANT(ASGUARD_PARAM_OMEGA_1);
    CONSTANT(ASGUARD_PARAM_OMEGA_2);
    CONSTANT(ASGUARD_PARAM_PHI_1);
    CONSTANT(ASGUARD_PARAM_PHI_2);
    CONSTANT(ASGUARD_PARAM_PHASE_FR);
    CONSTANT(ASGUARD_PARAM_PHASE_HL);
    CONSTANT(ASGUARD_PARAM_PHASE_HR);
    CONSTANT(ASGUARD_WHEEL_COUNT);
    CONSTANT(ASGUARD_WHEEL_FL);
    CONSTANT(ASGUARD_WHEEL_FR);
    CONSTANT(ASGUARD_WHEEL_HL);
    CONSTANT(ASGUARD_WHEEL_HR);
    CONSTANT(ASGUARD_CUTOFF_FRACTION);
    CONSTANT(ASGUARD_SETTLE_SECONDS);
    CONSTANT(ASGUARD_RECORD_PERIOD_S);
    CONSTANT(ASGUARD_BUFFER_SAMPLES);
    CONSTANT(ASGUARD_CAN_BITRATE);
    CONSTANT(ASGUARD_CAN_DLC);
    CONSTANT(ASGUARD_CAN_GAIT_PARAMETERS);
    CONSTANT(ASGUARD_CAN_ID_TRIAL_START);
    CONSTANT(ASGUARD_CAN_ID_GAIT_PARAMS);
    CONSTANT(ASGUARD_CAN_ID_TRIAL_ABORT);
    CONSTANT(ASGUARD_CAN_ID_TRIAL_RESULT);
    CONSTANT(ASGUARD_CAN_ID_IMU_TELEMETRY);
    CONSTANT(ASGUARD_CAN_ID_BOARD_STATUS);
    CONSTANT(ASGUARD_CAN_ID_SIM_TRUTH);
    CONSTANT(ASGUARD_TELEMETRY_PERIOD_MS);
    CONSTANT(ASGUARD_STATUS_PERIOD_MS);
    CONSTANT(ASGUARD_FITNESS_MODE_DISTANCE);
    CONSTANT(ASGUARD_FITNESS_MODE_VERTICAL);
    CONSTANT(ASGUARD_TRIAL_STATUS_OK);
    CONSTANT(ASGUARD_TRIAL_STATUS_TIMEOUT);
    CONSTANT(ASGUARD_TRIAL_STATUS_FALLEN);
    CONSTANT(ASGUARD_TRIAL_STATUS_MOTOR_FAULT);
    CONSTANT(ASGUARD_TRIAL_STATUS_ABORTED);
    CONSTANT(ASGUARD_TRIAL_STATUS_NO_GAIT);
    CONSTANT(ASGUARD_TRIAL_STATUS_BAD_REQUEST);
    CONSTANT(ASGUARD_BOARD_STATE_IDLE);
    CONSTANT(ASGUARD_BOARD_STATE_POSITIONING);
    CONSTANT(ASGUARD_BOARD_STATE_RUNNING);
    CONSTANT(ASGUARD_BOARD_STATE_DONE);
    CONSTANT(ASGUARD_BOARD_STATE_FAULT);
    CONSTANT(ASGUARD_FAULT_MOTOR_FL);
    CONSTANT(ASGUARD_FAULT_MOTOR_FR);
    CONSTANT(ASGUARD_FAULT_MOTOR_HL);
    CONSTANT(ASGUARD_FAULT_MOTOR_HR);
    CONSTANT(ASGUARD_FAULT_IMU);
    CONSTANT(ASGUARD_FAULT_LOW_BATTERY);
    CONSTANT(ASGUARD_FAULT_CAN_RX_OVERFLOW);
    CONSTANT(ASGUARD_FAULT_EMERGENCY_STOP);
    printf("\n");
}

static double read_double(void)
{
    double value;
    if (scanf("%lf", &value) != 1) {
        fprintf(stderr, "vectors: expected a number\n");
        exit(2);
    }
    return value;
}

static unsigned long read_unsigned(void)
{
    unsigned long value;
    if (scanf("%lu", &value) != 1) {
        fprintf(stderr, "vectors: expected an unsigned integer\n");
        exit(2);
    }
    return value;
}

static asguard_gait read_gait(void)
{
    asguard_gait gait;
    int i;
    for (i = 0; i < ASGUARD_GAIT_PARAMETER_COUNT; ++i) {
        gait.params[i] = (asguard_real)read_double();
    }
    gait.omega_max = (asguard_real)read_double();
    return gait;
}

static void print_real(asguard_real value)
{
    printf(" %.17g", (double)value);
}

static void run_speed(void)
{
    asguard_profile profile;
    asguard_real position;
    profile.omega_1 = (asguard_real)read_double();
    profile.omega_2 = (asguard_real)read_double();
    profile.phi_1 = (asguard_real)read_double();
    profile.phi_2 = (asguard_real)read_double();
    position = (asguard_real)read_double();
    printf("speed");
    print_real(asguard_speed_fraction(&profile, position));
    printf("\n");
}

static void run_contact(void)
{
    const asguard_gait gait = read_gait();
    printf("contact");
    print_real(asguard_contact_frequency_hz(&gait));
    printf("\n");
}

static void run_angles(void)
{
    const asguard_gait gait = read_gait();
    const asguard_real dt = (asguard_real)read_double();
    const unsigned long steps = read_unsigned();
    asguard_reference_angles reference;
    asguard_real speeds[ASGUARD_WHEEL_COUNT] = {0};
    unsigned long step;
    int wheel;
    asguard_reference_angles_init(&reference, &gait);
    for (step = 0; step < steps; ++step) {
        asguard_reference_angles_step(&reference, dt, speeds);
    }
    printf("angles");
    for (wheel = 0; wheel < ASGUARD_WHEEL_COUNT; ++wheel) {
        print_real(reference.angles[wheel]);
    }
    for (wheel = 0; wheel < ASGUARD_WHEEL_COUNT; ++wheel) {
        print_real(speeds[wheel]);
    }
    printf("\n");
}

static void run_gain(void)
{
    const asguard_real frequency = (asguard_real)read_double();
    const asguard_real cutoff = (asguard_real)read_double();
    printf("gain");
    print_real(asguard_chain_gain(frequency, cutoff));
    printf("\n");
}

static asguard_deviation_filter filter; /* 16 KB: static, not on the stack */

static void run_filter(void)
{
    const asguard_real rate = (asguard_real)read_double();
    const asguard_real contact = (asguard_real)read_double();
    const unsigned long count = read_unsigned();
    const bool ready = asguard_deviation_filter_init(&filter, rate, contact);
    asguard_real height = ASGUARD_R(0.0);
    unsigned long i;
    for (i = 0; i < count; ++i) {
        const asguard_real sample = (asguard_real)read_double();
        if (ready) {
            height = asguard_deviation_filter_add(&filter, sample);
        }
    }
    if (!ready) {
        printf("filter rejected\n");
        return;
    }
    printf("filter");
    print_real(asguard_deviation_mm(&filter));
    printf(" %lu %lu", (unsigned long)filter.buffer_length, (unsigned long)filter.merge);
    print_real(height);
    printf("\n");
}

static void print_packed(asguard_can_error error, const uint8_t data[8])
{
    int i;
    if (error != ASGUARD_CAN_OK) {
        printf("pack error %s\n", asguard_can_error_name(error));
        return;
    }
    printf("pack ");
    for (i = 0; i < 8; ++i) {
        printf("%02x", data[i]);
    }
    printf("\n");
}

static void run_pack(const char *command)
{
    uint8_t data[8];
    asguard_can_error error;
    if (strcmp(command, "pack_trial_start") == 0) {
        asguard_trial_start message;
        message.trial_id = (uint32_t)read_unsigned();
        message.duration_ms = (uint16_t)read_unsigned();
        message.fitness_mode = (uint8_t)read_unsigned();
        message.omega_max = read_double();
        error = asguard_pack_trial_start(&message, data);
    } else if (strcmp(command, "pack_gait") == 0) {
        asguard_gait_params message;
        int i;
        for (i = 0; i < ASGUARD_CAN_GAIT_PARAMETERS; ++i) {
            message.params[i] = read_double();
        }
        error = asguard_pack_gait_params(&message, data);
    } else if (strcmp(command, "pack_abort") == 0) {
        asguard_trial_abort message;
        message.trial_id = (uint32_t)read_unsigned();
        error = asguard_pack_trial_abort(&message, data);
    } else if (strcmp(command, "pack_result") == 0) {
        asguard_trial_result message;
        message.trial_id = (uint32_t)read_unsigned();
        message.distance_m = read_double();
        message.vertical_deviation_mm = read_double();
        message.status = (uint8_t)read_unsigned();
        error = asguard_pack_trial_result(&message, data);
    } else if (strcmp(command, "pack_telemetry") == 0) {
        asguard_imu_telemetry message;
        message.trial_id_low = (uint16_t)read_unsigned();
        message.sample_index = (uint16_t)read_unsigned();
        message.vertical_acceleration = read_double();
        message.roll_angle = read_double();
        error = asguard_pack_imu_telemetry(&message, data);
    } else if (strcmp(command, "pack_sim_truth") == 0) {
        asguard_sim_truth message;
        message.trial_id = (uint32_t)read_unsigned();
        message.com_deviation_mm = read_double();
        message.imu_point_deviation_mm = read_double();
        error = asguard_pack_sim_truth(&message, data);
    } else {
        asguard_board_status message;
        message.state = (uint8_t)read_unsigned();
        message.fault_bits = (uint8_t)read_unsigned();
        message.battery_v = read_double();
        message.trial_id_low = (uint16_t)read_unsigned();
        message.elapsed_ms = (uint32_t)read_unsigned();
        error = asguard_pack_board_status(&message, data);
    }
    print_packed(error, data);
}

static void print_unpacked(const asguard_can_message *message)
{
    int i;
    switch (message->id) {
    case ASGUARD_CAN_ID_TRIAL_START:
        printf("unpack TRIAL_START %lu %lu %lu %.17g\n", (unsigned long)message->as.trial_start.trial_id,
               (unsigned long)message->as.trial_start.duration_ms, (unsigned long)message->as.trial_start.fitness_mode,
               message->as.trial_start.omega_max);
        break;
    case ASGUARD_CAN_ID_GAIT_PARAMS:
        printf("unpack GAIT_PARAMS");
        for (i = 0; i < ASGUARD_CAN_GAIT_PARAMETERS; ++i) {
            printf(" %.17g", message->as.gait_params.params[i]);
        }
        printf("\n");
        break;
    case ASGUARD_CAN_ID_TRIAL_ABORT:
        printf("unpack TRIAL_ABORT %lu\n", (unsigned long)message->as.trial_abort.trial_id);
        break;
    case ASGUARD_CAN_ID_TRIAL_RESULT:
        printf("unpack TRIAL_RESULT %lu %.17g %.17g %lu\n", (unsigned long)message->as.trial_result.trial_id,
               message->as.trial_result.distance_m, message->as.trial_result.vertical_deviation_mm,
               (unsigned long)message->as.trial_result.status);
        break;
    case ASGUARD_CAN_ID_IMU_TELEMETRY:
        printf("unpack IMU_TELEMETRY %lu %lu %.17g %.17g\n", (unsigned long)message->as.imu_telemetry.trial_id_low,
               (unsigned long)message->as.imu_telemetry.sample_index, message->as.imu_telemetry.vertical_acceleration,
               message->as.imu_telemetry.roll_angle);
        break;
    case ASGUARD_CAN_ID_SIM_TRUTH:
        printf("unpack SIM_TRUTH %lu %.17g %.17g\n", (unsigned long)message->as.sim_truth.trial_id,
               message->as.sim_truth.com_deviation_mm, message->as.sim_truth.imu_point_deviation_mm);
        break;
    default:
        printf("unpack BOARD_STATUS %lu %lu %.17g %lu %lu\n", (unsigned long)message->as.board_status.state,
               (unsigned long)message->as.board_status.fault_bits, message->as.board_status.battery_v,
               (unsigned long)message->as.board_status.trial_id_low, (unsigned long)message->as.board_status.elapsed_ms);
        break;
    }
}

static void run_unpack(void)
{
    const uint32_t id = (uint32_t)read_unsigned();
    const uint8_t dlc = (uint8_t)read_unsigned();
    char hex[2 * 64 + 1];
    uint8_t data[64] = {0};
    asguard_can_message message;
    asguard_can_error error;
    size_t i, length;
    if (scanf("%128s", hex) != 1) {
        fprintf(stderr, "vectors: expected hex bytes or -\n");
        exit(2);
    }
    length = strcmp(hex, "-") == 0 ? 0 : strlen(hex) / 2;
    for (i = 0; i < length; ++i) {
        char byte[3] = {hex[2 * i], hex[2 * i + 1], '\0'};
        data[i] = (uint8_t)strtoul(byte, NULL, 16);
    }
    error = asguard_can_unpack(id, data, dlc, &message);
    if (error != ASGUARD_CAN_OK) {
        printf("unpack error %s\n", asguard_can_error_name(error));
        return;
    }
    print_unpacked(&message);
}

int main(void)
{
    char command[32];
    while (scanf("%31s", command) == 1) {
        if (strcmp(command, "constants") == 0) {
            run_constants();
        } else if (strcmp(command, "speed") == 0) {
            run_speed();
        } else if (strcmp(command, "contact") == 0) {
            run_contact();
        } else if (strcmp(command, "angles") == 0) {
            run_angles();
        } else if (strcmp(command, "gain") == 0) {
            run_gain();
        } else if (strcmp(command, "filter") == 0) {
            run_filter();
        } else if (strncmp(command, "pack_", 5) == 0) {
            run_pack(command);
        } else if (strcmp(command, "unpack") == 0) {
            run_unpack();
        } else {
            fprintf(stderr, "vectors: unknown command %s\n", command);
            return 2;
        }
    }
    return 0;
}
