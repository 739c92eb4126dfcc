/* cartpole-hil controller firmware, portable C99 core.
 *
 * The same firmware as controller/firmware.py, operation for operation: E2E check of EncoderAngle frames,
 * encoder decoding, cart-velocity estimate, HOICD / ESO observers, the four control laws with the T-S
 * memberships, saturation, the INIT / RUN / SAFE state machine, the ControllerStatus heartbeat and the
 * non-finite guard; with SecOC on (cfw_params_t.secoc), AUTOSAR SecOC on every frame: its own AES-128 and
 * AES-CMAC (RFC 4493), the freshness values, the truncated MACs. No dynamic allocation, no I/O; one static
 * state struct (a single instance per image).
 *
 * A board support package fills a cfw_params_t once (gains, observer matrices, frame layout: see
 * docs/firmware.md), calls cfw_init, then cfw_tick every control period with the frames received since the
 * last tick (or cfw_receive from the RX interrupt, frame by frame) and sends the frames cfw_tick returns.
 *
 * FW_FLOAT selects the arithmetic of the control path (default double; -DFW_FLOAT=float for a single-precision
 * FPU such as the Cortex-M4F's). Timestamps are always double seconds.
 */
#ifndef CFW_H
#define CFW_H

#include <stdint.h>

#ifndef FW_FLOAT
#define FW_FLOAT double
#endif
typedef FW_FLOAT fw_real;

#define CFW_ABI_VERSION 4u
#define CFW_MAX_DLC 64u /* a CAN FD frame's data (SecOC's secured PDUs are longer than 8 bytes) */
#define CFW_MAX_TX 2u /* ForceCommand every tick, ControllerStatus every status period */

/* states (ControllerStatus.State) */
#define CFW_STATE_INIT 0u
#define CFW_STATE_RUN 1u
#define CFW_STATE_SAFE 2u
#define CFW_STATE_FAULT 3u /* latched interlock trip: zero force until the next cfw_init */
/* ForceCommand.Mode */
#define CFW_MODE_RUN 0u
#define CFW_MODE_SAFE 1u
#define CFW_MODE_FAULT 2u
/* trip reasons (ControllerStatus.TripReason), a bit mask */
#define CFW_TRIP_NONE 0u
#define CFW_TRIP_PHI 1u
#define CFW_TRIP_X 2u
/* laws, observers, cart-velocity estimators, observer start */
#define CFW_LAW_LQR 0u
#define CFW_LAW_TS 1u
#define CFW_LAW_INTEGRATED 2u
#define CFW_LAW_REF11 3u
#define CFW_OBS_NONE 0u   /* backward difference */
#define CFW_OBS_HOICD 1u
#define CFW_OBS_ESO 2u
#define CFW_INIT_ZERO 0u
#define CFW_INIT_MEASURED 1u
/* receive status: E2E_P01CheckStatusType with AUTOSAR's values, then the frames refused before the check
 * (bus/codec.py's E2E_P01STATUS_* and RX_BAD_LENGTH) */
#define CFW_E2E_OK 0x00u
#define CFW_E2E_NONEWDATA 0x01u
#define CFW_E2E_WRONGCRC 0x02u
#define CFW_E2E_SYNC 0x03u
#define CFW_E2E_INITIAL 0x04u
#define CFW_E2E_REPEATED 0x05u
#define CFW_E2E_OKSOMELOST 0x06u
#define CFW_E2E_WRONGSEQUENCE 0x07u
#define CFW_RX_BAD_LENGTH 0x08u /* length is not the DLC: refused before the E2E check */
#define CFW_RX_N_STATUS 9u
#define CFW_RX_AUTH_FAILED 0x09u /* SecOC refused the frame (freshness or MAC): never reaches the E2E check */
#define CFW_RX_IGNORED 255u /* another CAN ID */
/* E2E_P01DataIDMode */
#define CFW_DATAID_BOTH 0u
#define CFW_DATAID_ALT 1u
#define CFW_DATAID_LOW 2u
#define CFW_DATAID_NIBBLE 3u
#define CFW_P01_MAXCOUNTER 14u
/* cfw_init results */
#define CFW_OK 0
#define CFW_ERR_NULL -1
#define CFW_ERR_CHOICE -2     /* law, observer, cart velocity or observer start out of range */
#define CFW_ERR_TIMING -3     /* period, timeout or status period not positive */
#define CFW_ERR_LAYOUT -4     /* a frame or signal layout does not fit its frame */
#define CFW_ERR_BOUNDS -5     /* a T-S bound with min >= max */
#define CFW_ERR_ENVELOPE -6   /* an envelope not positive, or the arm envelope not inside the trip envelope */
#define CFW_ERR_SECOC -7      /* SecOC on with a window outside 1..255 */
/* SecOC: counts of EncoderAngle authentication results (cfw_telemetry_t.secoc_counts) */
#define CFW_SECOC_OK 0u
#define CFW_SECOC_MAC_FAILED 1u
#define CFW_SECOC_FRESHNESS_FAILED 2u

/* One little-endian signal: raw = (payload >> shift) & ((1 << bits) - 1), phys = raw * scale + offset. */
typedef struct {
    fw_real scale;
    fw_real offset;
    int32_t raw_min;
    int32_t raw_max;
    uint8_t shift;
    uint8_t bits;
    uint8_t is_signed;
    uint8_t pad_;
} cfw_signal_t;

/* One frame: CAN ID, length, E2E Profile 1 data ID and data ID mode. The CRC is byte 0, the counter (0..14) the
 * low nibble of byte 1 (in mode NIBBLE the data ID's nibble its high nibble). */
typedef struct {
    uint32_t can_id;
    uint16_t data_id;
    uint8_t dlc;
    uint8_t data_id_mode; /* CFW_DATAID_* */
} cfw_message_t;

typedef struct {
    uint32_t abi_version;  /* CFW_ABI_VERSION */
    uint32_t law;          /* CFW_LAW_* */
    uint32_t observer;     /* CFW_OBS_*: the phi_dot estimator */
    uint32_t x_hoicd;      /* 1: x_dot from a HOICD on x, 0: backward difference ("auto" resolved by the caller) */
    uint32_t observer_init;/* CFW_INIT_*: the first arm only; a re-arm always starts at the measurement */
    uint32_t rearm_frames; /* good frames in a row (no gap longer than timeout_s) needed to leave SAFE */
    uint32_t max_delta_counter_init;      /* E2E Profile 1 MaxDeltaCounterInit, 0..14 */
    uint32_t max_no_new_or_repeated_data; /* MaxNoNewOrRepeatedData, 0..14 */
    uint32_t sync_counter_init;           /* SyncCounterInit, 0..14 */
    uint32_t pad_;
    double period_s;        /* tick period, also the observers' sample time */
    double timeout_s;       /* SAFE after this long without a valid encoder frame */
    double status_period_s; /* ControllerStatus period */
    fw_real u_max;          /* output saturation, N */
    fw_real trip_phi, trip_x; /* interlock: a measured |phi| (rad) or |x| (m) beyond these latches FAULT */
    fw_real arm_phi, arm_x;   /* arming (first, or after SAFE) only with |phi| and |x| within these */
    fw_real m_p, m_c, l;    /* plant, for z1 and the ESO input gain */
    fw_real lqr_k[4];       /* u = -K x */
    fw_real ts_f[2][16];    /* PDC gains by column: ts_f[j][m] = F_m[j] */
    fw_real ts_lo[4], ts_hi[4];
    fw_real ref11_f[4][16];
    fw_real ref11_lo[4], ref11_hi[4];
    /* discrete observers (first-order hold, computed offline): Phi (3x3 row-major), then the input columns
     * G0 and G1 of the measurement; the ESO also G0 and G1 of v = b u (21 values; the HOICD uses 15) */
    fw_real phi_obs[21];
    fw_real x_obs[15];
    cfw_message_t encoder, force, status;
    cfw_signal_t phi, x, end_stop;                           /* EncoderAngle */
    cfw_signal_t force_n, mode;                              /* ForceCommand */
    cfw_signal_t st_state, st_crc, st_counter, st_timeouts, st_overruns, st_trip; /* ControllerStatus */
    /* SecOC (bus/secoc.py's layout): secured PDU = authentic PDU | FV & 0xFF | MAC[0..2], zero-padded to the
     * CAN FD length; MAC = AES-128-CMAC(key, DataID BE16 | authentic PDU | FV BE32) */
    uint32_t secoc;            /* 1: on */
    uint32_t secoc_window;     /* a received FV may lead the last accepted by at most this (1..255) */
    uint16_t secoc_data_id[3]; /* encoder, force, status */
    uint16_t pad2_;
    uint8_t secoc_key[16];     /* AES-128 key (expanded at cfw_init; the BSP may clear its copy after) */
} cfw_params_t;

/* A CAN frame as the BSP hands it over (rx: with its arrival time) or receives it to send (tx). */
typedef struct {
    double t;
    uint32_t can_id;
    uint8_t len;
    uint8_t data[CFW_MAX_DLC];
    uint8_t pad_[3];
} cfw_frame_t;

/* What the firmware exposes for telemetry (read-only for the BSP). */
typedef struct {
    fw_real phi_meas, x_meas;       /* last valid measurement */
    fw_real phi_dot_hat, x_dot_hat; /* last estimates */
    fw_real u_cmd;                  /* last command (0 in INIT / SAFE) */
    uint32_t state;                 /* CFW_STATE_* */
    uint32_t crc_errors, counter_errors, length_errors, timeouts, tick_overruns;
    uint32_t frames_ok, frames_rejected, nonfinite_faults;
    uint32_t last_rx_status;        /* CFW_E2E_* / CFW_RX_* of the last encoder frame or check */
    uint32_t tx_saturations;        /* values clipped to a transmitted signal's range */
    uint32_t e2e_counts[CFW_RX_N_STATUS]; /* EncoderAngle checks and refused frames, by status */
    uint32_t trips;                 /* latched trips (0 or 1 until the next cfw_init) */
    uint32_t trip_reason;           /* CFW_TRIP_* bits of the trip */
    uint32_t arm_refusals;          /* ticks that would have armed with the measurement outside the arm envelope */
    uint32_t pad_;
    double t_trip;                  /* tick time of the trip (NaN: none) */
    uint32_t secoc_counts[3];       /* EncoderAngle: CFW_SECOC_OK, _MAC_FAILED, _FRESHNESS_FAILED */
    uint32_t pad2_;
} cfw_telemetry_t;

/* Check and take the parameters, reset every state. Returns CFW_OK or a CFW_ERR_*. */
int cfw_init(const cfw_params_t *params);

/* RX path, one frame (from the RX interrupt or the mailbox): the length check, then E2E_P01Check with
 * NewDataAvailable = TRUE; other CAN IDs are ignored. Returns the status (CFW_E2E_*, CFW_RX_*). */
uint32_t cfw_receive(uint32_t can_id, const uint8_t *data, uint32_t len, double t);

/* One control period at time `now`: processes rx[0..n_rx) in order (may be NULL / 0 when the frames came
 * through cfw_receive), ends the E2E check's cycle (E2E_P01Check with NewDataAvailable = FALSE when no
 * encoder frame reached the check since the last tick), then runs the periodic task; writes up to CFW_MAX_TX frames to tx (tx_cap >= 2) and
 * returns how many. */
uint32_t cfw_tick(double now, const cfw_frame_t *rx, uint32_t n_rx, cfw_frame_t *tx, uint32_t tx_cap);

/* The configured control law at a state, without saturation (a pure function of the parameters; for
 * diagnostics and tests). */
fw_real cfw_law(fw_real x, fw_real x_dot, fw_real phi, fw_real phi_dot);

/* The telemetry block (valid for the image's lifetime). */
const cfw_telemetry_t *cfw_telemetry(void);

/* AES-128 (FIPS-197) of one block, and AES-CMAC (RFC 4493) of msg[0..len), with the key schedule on the
 * stack: what the SecOC path uses, exposed for tests against the standards' vectors. */
void cfw_aes128_encrypt(const uint8_t key[16], const uint8_t in[16], uint8_t out[16]);
void cfw_aes_cmac(const uint8_t key[16], const uint8_t *msg, uint32_t len, uint8_t mac[16]);

/* SecOC's freshness values, [0] the last EncoderAngle FV accepted, [1] and [2] the last ForceCommand and
 * ControllerStatus FVs sent: read to keep them between runs (non-volatile memory on a target), and set after
 * cfw_init to resume from them. */
void cfw_secoc_freshness(uint32_t fv[3]);
void cfw_secoc_set_freshness(const uint32_t fv[3]);

/* sizeof of the ABI structs, for a host checking its mirror: 0 params, 1 frame, 2 telemetry, 3 fw_real. */
uint32_t cfw_abi_size(uint32_t which);

#endif
