/**
 * @file ammr_e2e.h
 *
 * @brief E2E protection of the AMMR CAN contract: AUTOSAR E2E Profile 1 (E2E_P01, data ID mode
 *        E2E_P01_DATAID_BOTH): CRC, alive counter, receiver checker.
 *
 * Hand-written (not generated); the numbers it depends on (data IDs, counter modulus, max delta,
 * sync frames, receive timeouts) come from the generated ammr_e2e_ids.h. Semantics mirror the
 * Python side (ammr.protocol.crc, ammr.protocol.e2e); golden_test.c checks that they agree.
 *
 * Frame layout of every protected frame (8 bytes, little-endian, see ammr.dbc):
 *   byte 0      Profile 1 CRC: the CRC-8/SAE-J1850 polynomial (0x1D, not reflected) run from
 *               0x00 with no final XOR over data ID low byte, data ID high byte, then payload
 *               bytes 1..7 (an E2E library's E2E_P01Protect with CRCOffset 0, CounterOffset 8
 *               writes the same bytes);
 *   byte 1      bits 0..3: alive counter (0..14, +1 per transmission; 15 is invalid), bits 4..7: payload;
 *   bytes 2..7  payload.
 *
 * Receiver statuses (ammr_e2e_check):
 *   INITIAL         accepted  first frame, after a reset, or first after a timeout (more than
 *                             timeout_ms after the last accepted frame)
 *   OK              accepted  counter advanced by 1
 *   OK_SOME_LOST    accepted  advanced by 2..max_delta (last_lost = delta - 1)
 *   REPEATED        rejected  same counter as the last accepted frame
 *   WRONG_SEQUENCE  rejected  advanced by more than max_delta; resynchronises, or (resync false:
 *                             a forward window, the event frames) a stale copy, state unchanged
 *   SYNC            rejected  one of the sync_frames consecutive frames after WRONG_SEQUENCE
 *   CRC_ERROR       rejected  CRC mismatch; sequence state unchanged
 *   NO_NEW_DATA     (poll)    nothing accepted for longer than timeout_ms
 *
 * Time is passed in as a monotonic millisecond tick (e.g. HAL_GetTick()); differences are
 * computed modulo 2^32, so the 49.7-day wrap of a uint32_t tick is harmless. Nothing here
 * allocates, blocks or reads a clock; every function is O(1) (the CRC is O(length)).
 * A checker is not thread/ISR safe: use one per frame from one context.
 */

#ifndef AMMR_E2E_H
#define AMMR_E2E_H

#ifdef __cplusplus
extern "C" {
#endif

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "ammr_e2e_ids.h"

/** Result of a receive check. Names (ammr_e2e_status_name) match Python's E2EStatus names. */
typedef enum {
    AMMR_E2E_NONE = 0,          /**< poll: data is fresh (Python: None); also "no frame checked yet" */
    AMMR_E2E_OK,
    AMMR_E2E_OK_SOME_LOST,
    AMMR_E2E_INITIAL,
    AMMR_E2E_REPEATED,
    AMMR_E2E_WRONG_SEQUENCE,
    AMMR_E2E_SYNC,
    AMMR_E2E_CRC_ERROR,
    AMMR_E2E_NO_NEW_DATA
} ammr_e2e_status_t;

/** True for the statuses whose frame may be used: OK, OK_SOME_LOST, INITIAL. */
bool ammr_e2e_accepted(ammr_e2e_status_t status);

/** "OK", "OK_SOME_LOST", "INITIAL", ..., "NONE" for AMMR_E2E_NONE, "?" for anything else. */
const char *ammr_e2e_status_name(ammr_e2e_status_t status);

/* ---- CRC ------------------------------------------------------------------------------- */

/** The bare CRC register (polynomial 0x1D, MSB first) after running len bytes from crc. */
uint8_t ammr_crc8_update(uint8_t crc, const uint8_t *data, size_t len);

/** Catalogue CRC-8/SAE-J1850 of len bytes (init 0xFF, xorout 0xFF). Check: "123456789" -> 0x4B. */
uint8_t ammr_crc8_sae_j1850(const uint8_t *data, size_t len);

/** The E2E Profile 1 CRC of an 8-byte frame: over data_id (low, high byte), then payload[1..7]. */
uint8_t ammr_e2e_crc(uint16_t data_id, const uint8_t payload[8]);

/** True if payload[0] holds the E2E CRC of the frame. */
bool ammr_e2e_crc_ok(uint16_t data_id, const uint8_t payload[8]);

/** The alive counter of a protected frame (low nibble of byte 1). */
uint8_t ammr_e2e_counter_of(const uint8_t payload[8]);

/* ---- Sender ---------------------------------------------------------------------------- */

/**
 * Write counter (0..14) into the low nibble of payload[1] (the high nibble is
 * kept) and then the CRC into payload[0]. Call it after *_pack() of the frame.
 */
void ammr_e2e_write(uint8_t payload[8], uint16_t data_id, uint8_t counter);

/** The sender's alive counter of one protected frame; the first frame carries counter 0. */
typedef struct {
    uint8_t counter;            /**< counter of the next frame */
} ammr_e2e_sender_t;

void ammr_e2e_sender_init(ammr_e2e_sender_t *sender);

/**
 * Protect one packed frame with the sender's next counter (ammr_e2e_write) and advance the
 * counter (14 wraps to 0). Returns the counter written. One sender state per frame (data ID).
 */
uint8_t ammr_e2e_protect(ammr_e2e_sender_t *sender, uint16_t data_id, uint8_t payload[8]);

/* ---- Receiver -------------------------------------------------------------------------- */

/** Receiver-side state of one protected frame. Read the fields; change them only through the API. */
typedef struct {
    /* settings */
    uint8_t modulus;            /**< counter modulus (15) */
    uint8_t max_delta;          /**< largest accepted counter step (OK_SOME_LOST above 1) */
    uint8_t sync_frames;        /**< consecutive frames needed after WRONG_SEQUENCE */
    uint32_t timeout_ms;        /**< receive timeout; 0: no timeout */
    bool resync;                /**< false: a step beyond max_delta is a stale copy, state unchanged */
    uint32_t period_ms;         /**< freshness rule: the sender's period (0: off) */
    uint32_t fresh_tol_ms;      /**< freshness rule: how much sooner than its schedule a frame may arrive */
    bool has_ref;               /**< ref_ms valid */
    uint32_t ref_ms;            /**< the sender's earliest schedule phase (see ammr_e2e_checker_set_freshness) */
    /* sequence state */
    bool has_last;              /**< last_counter valid (false: next frame is INITIAL) */
    uint8_t last_counter;
    bool has_time;              /**< last_ms valid (a frame has been accepted) */
    uint32_t last_ms;           /**< time of the last accepted frame */
    uint8_t sync_left;
    bool timed_out;             /**< NO_NEW_DATA already counted for this silence */
    /* results */
    ammr_e2e_status_t status;   /**< result of the last check/crc_error/poll that returned one */
    uint8_t last_lost;          /**< frames lost before the last checked frame */
    /* counters (never reset; wrap at 2^32) */
    uint32_t accepted;
    uint32_t lost;              /**< frames inferred missing in OK_SOME_LOST steps */
    uint32_t repeated;
    uint32_t wrong_sequence;
    uint32_t sync;
    uint32_t crc_errors;
    uint32_t timeouts;          /**< NO_NEW_DATA periods seen by ammr_e2e_poll, once per silence */
} ammr_e2e_checker_t;

/** Init with the spec's [e2e] settings (ammr_e2e_ids.h) and a receive timeout, e.g.
 *  ammr_e2e_checker_init(&c, AMMR_E2E_TIMEOUT_MS_WHEEL_COMMAND). */
void ammr_e2e_checker_init(ammr_e2e_checker_t *checker, uint32_t timeout_ms);

/** Init for one protected frame with its own settings from ammr_e2e_ids.h (largest step,
 *  receive timeout). Returns false (and leaves the checker untouched) if frame_id is not E2E
 *  protected. */
bool ammr_e2e_checker_init_for(ammr_e2e_checker_t *checker, uint32_t frame_id);

/** Init with explicit settings (tests, or a frame with its own settings). */
void ammr_e2e_checker_init_with(ammr_e2e_checker_t *checker, uint8_t modulus, uint8_t max_delta,
                                uint8_t sync_frames, uint32_t timeout_ms);

/** resync false: a step beyond max_delta is rejected as WRONG_SEQUENCE without adopting its
 *  counter (a forward window; ammr_e2e_checker_init_for sets it from ammr_e2e_ids.h). */
void ammr_e2e_checker_set_resync(ammr_e2e_checker_t *checker, bool resync);

/** Freshness rule of a periodic frame (behaviour.toml e2e_freshness; init_for sets it): a frame
 *  delta counters after the last accepted one must arrive no sooner than ref_ms + delta *
 *  period_ms - tol_ms, where ref_ms is the earliest schedule phase seen (ref = min(ref + delta *
 *  period, now) on each accepted frame, now on an INITIAL one); else it is a stale copy:
 *  WRONG_SEQUENCE, state unchanged. period_ms 0 turns it off. */
void ammr_e2e_checker_set_freshness(ammr_e2e_checker_t *checker, uint32_t period_ms, uint32_t tol_ms);

/** Forget the sequence (e.g. the sender rebooted): the next frame is INITIAL. Counters,
 *  last_ms and the timeout state are kept (as in Python's E2EChecker.reset). */
void ammr_e2e_checker_reset(ammr_e2e_checker_t *checker);

/** Judge the counter of a frame whose CRC was correct, received at now_ms. A frame more than
 *  timeout_ms after the last accepted one starts a new sequence (INITIAL). As in Python, a
 *  resynchronisation in progress (sync_left) is not cancelled by that: see README.md. */
ammr_e2e_status_t ammr_e2e_check(ammr_e2e_checker_t *checker, uint8_t counter, uint32_t now_ms);

/** Count a frame whose CRC was wrong; returns AMMR_E2E_CRC_ERROR. Sequence state unchanged. */
ammr_e2e_status_t ammr_e2e_crc_error(ammr_e2e_checker_t *checker);

/** CRC check, then counter check, of one received frame: what a receive ISR/task calls. A
 *  counter of 15 (not a Profile 1 value) is rejected as AMMR_E2E_CRC_ERROR. */
ammr_e2e_status_t ammr_e2e_receive(ammr_e2e_checker_t *checker, uint16_t data_id,
                                   const uint8_t payload[8], uint32_t now_ms);

/**
 * Call periodically: AMMR_E2E_NO_NEW_DATA while nothing was accepted for more than timeout_ms
 * (counted once per silence in timeouts), AMMR_E2E_NONE while data is fresh, before the first
 * accepted frame, or when timeout_ms is 0.
 */
ammr_e2e_status_t ammr_e2e_poll(ammr_e2e_checker_t *checker, uint32_t now_ms);

#ifdef __cplusplus
}
#endif

#endif /* AMMR_E2E_H */
