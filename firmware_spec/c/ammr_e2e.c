/**
 * @file ammr_e2e.c
 *
 * @brief E2E protection of the AMMR CAN contract (see ammr_e2e.h). Hand-written, C99.
 *
 * Build option: -DAMMR_E2E_CRC_BITWISE computes the CRC bit by bit (no 256-byte table in
 * flash, ~8x slower). Both forms give the same result; golden_test.c is run with both.
 */

#include "ammr_e2e.h"

/* The code below implements exactly these settings; a spec that changes them must change it. */
#if AMMR_E2E_CRC_POLY != 0x1D || AMMR_E2E_CRC_INIT != 0x00 || AMMR_E2E_CRC_XOR_OUT != 0x00
#error "ammr_e2e.c implements the E2E Profile 1 CRC (poly 0x1D, start 0x00, no final XOR); the spec says otherwise"
#endif
#if AMMR_E2E_CRC_BYTE != 0
#error "ammr_e2e.c puts the CRC in byte 0 and the counter in the low nibble of byte 1"
#endif
#if AMMR_E2E_COUNTER_MODULUS != 15
#error "ammr_e2e.c assumes the E2E Profile 1 alive counter (0..14, modulus 15)"
#endif

#ifndef AMMR_E2E_CRC_BITWISE
/* CRC-8, polynomial 0x1D, MSB first: table[b] = register after shifting b through 8 steps. */
static const uint8_t crc8_table[256] = {
    0x00u, 0x1Du, 0x3Au, 0x27u, 0x74u, 0x69u, 0x4Eu, 0x53u,
    0xE8u, 0xF5u, 0xD2u, 0xCFu, 0x9Cu, 0x81u, 0xA6u, 0xBBu,
    0xCDu, 0xD0u, 0xF7u, 0xEAu, 0xB9u, 0xA4u, 0x83u, 0x9Eu,
    0x25u, 0x38u, 0x1Fu, 0x02u, 0x51u, 0x4Cu, 0x6Bu, 0x76u,
    0x87u, 0x9Au, 0xBDu, 0xA0u, 0xF3u, 0xEEu, 0xC9u, 0xD4u,
    0x6Fu, 0x72u, 0x55u, 0x48u, 0x1Bu, 0x06u, 0x21u, 0x3Cu,
    0x4Au, 0x57u, 0x70u, 0x6Du, 0x3Eu, 0x23u, 0x04u, 0x19u,
    0xA2u, 0xBFu, 0x98u, 0x85u, 0xD6u, 0xCBu, 0xECu, 0xF1u,
    0x13u, 0x0Eu, 0x29u, 0x34u, 0x67u, 0x7Au, 0x5Du, 0x40u,
    0xFBu, 0xE6u, 0xC1u, 0xDCu, 0x8Fu, 0x92u, 0xB5u, 0xA8u,
    0xDEu, 0xC3u, 0xE4u, 0xF9u, 0xAAu, 0xB7u, 0x90u, 0x8Du,
    0x36u, 0x2Bu, 0x0Cu, 0x11u, 0x42u, 0x5Fu, 0x78u, 0x65u,
    0x94u, 0x89u, 0xAEu, 0xB3u, 0xE0u, 0xFDu, 0xDAu, 0xC7u,
    0x7Cu, 0x61u, 0x46u, 0x5Bu, 0x08u, 0x15u, 0x32u, 0x2Fu,
    0x59u, 0x44u, 0x63u, 0x7Eu, 0x2Du, 0x30u, 0x17u, 0x0Au,
    0xB1u, 0xACu, 0x8Bu, 0x96u, 0xC5u, 0xD8u, 0xFFu, 0xE2u,
    0x26u, 0x3Bu, 0x1Cu, 0x01u, 0x52u, 0x4Fu, 0x68u, 0x75u,
    0xCEu, 0xD3u, 0xF4u, 0xE9u, 0xBAu, 0xA7u, 0x80u, 0x9Du,
    0xEBu, 0xF6u, 0xD1u, 0xCCu, 0x9Fu, 0x82u, 0xA5u, 0xB8u,
    0x03u, 0x1Eu, 0x39u, 0x24u, 0x77u, 0x6Au, 0x4Du, 0x50u,
    0xA1u, 0xBCu, 0x9Bu, 0x86u, 0xD5u, 0xC8u, 0xEFu, 0xF2u,
    0x49u, 0x54u, 0x73u, 0x6Eu, 0x3Du, 0x20u, 0x07u, 0x1Au,
    0x6Cu, 0x71u, 0x56u, 0x4Bu, 0x18u, 0x05u, 0x22u, 0x3Fu,
    0x84u, 0x99u, 0xBEu, 0xA3u, 0xF0u, 0xEDu, 0xCAu, 0xD7u,
    0x35u, 0x28u, 0x0Fu, 0x12u, 0x41u, 0x5Cu, 0x7Bu, 0x66u,
    0xDDu, 0xC0u, 0xE7u, 0xFAu, 0xA9u, 0xB4u, 0x93u, 0x8Eu,
    0xF8u, 0xE5u, 0xC2u, 0xDFu, 0x8Cu, 0x91u, 0xB6u, 0xABu,
    0x10u, 0x0Du, 0x2Au, 0x37u, 0x64u, 0x79u, 0x5Eu, 0x43u,
    0xB2u, 0xAFu, 0x88u, 0x95u, 0xC6u, 0xDBu, 0xFCu, 0xE1u,
    0x5Au, 0x47u, 0x60u, 0x7Du, 0x2Eu, 0x33u, 0x14u, 0x09u,
    0x7Fu, 0x62u, 0x45u, 0x58u, 0x0Bu, 0x16u, 0x31u, 0x2Cu,
    0x97u, 0x8Au, 0xADu, 0xB0u, 0xE3u, 0xFEu, 0xD9u, 0xC4u,
};

static uint8_t crc8_step(uint8_t crc, uint8_t byte)
{
    return crc8_table[(uint8_t)(crc ^ byte)];
}
#else
static uint8_t crc8_step(uint8_t crc, uint8_t byte)
{
    unsigned int reg = (unsigned int)(crc ^ byte);
    int bit;

    for (bit = 0; bit < 8; bit++) {
        reg = (reg & 0x80u) ? ((reg << 1) ^ 0x1Du) : (reg << 1);
    }

    return (uint8_t)(reg & 0xFFu);
}
#endif

bool ammr_e2e_accepted(ammr_e2e_status_t status)
{
    return (status == AMMR_E2E_OK) || (status == AMMR_E2E_OK_SOME_LOST) || (status == AMMR_E2E_INITIAL);
}

const char *ammr_e2e_status_name(ammr_e2e_status_t status)
{
    switch (status) {
    case AMMR_E2E_NONE: return "NONE";
    case AMMR_E2E_OK: return "OK";
    case AMMR_E2E_OK_SOME_LOST: return "OK_SOME_LOST";
    case AMMR_E2E_INITIAL: return "INITIAL";
    case AMMR_E2E_REPEATED: return "REPEATED";
    case AMMR_E2E_WRONG_SEQUENCE: return "WRONG_SEQUENCE";
    case AMMR_E2E_SYNC: return "SYNC";
    case AMMR_E2E_CRC_ERROR: return "CRC_ERROR";
    case AMMR_E2E_NO_NEW_DATA: return "NO_NEW_DATA";
    default: return "?";
    }
}

uint8_t ammr_crc8_update(uint8_t crc, const uint8_t *data, size_t len)
{
    size_t i;

    for (i = 0u; i < len; i++) {
        crc = crc8_step(crc, data[i]);
    }

    return crc;
}

uint8_t ammr_crc8_sae_j1850(const uint8_t *data, size_t len)
{
    return (uint8_t)(ammr_crc8_update(0xFFu, data, len) ^ 0xFFu);
}

uint8_t ammr_e2e_crc(uint16_t data_id, const uint8_t payload[8])
{
    uint8_t crc = (uint8_t)AMMR_E2E_CRC_INIT;
    size_t i;

    /* E2E_P01_DATAID_BOTH: data ID low byte, high byte, then the frame without its CRC byte. */
    crc = crc8_step(crc, (uint8_t)(data_id & 0xFFu));
    crc = crc8_step(crc, (uint8_t)(data_id >> 8));
    for (i = 1u; i < 8u; i++) {
        crc = crc8_step(crc, payload[i]);
    }

    return (uint8_t)(crc ^ (uint8_t)AMMR_E2E_CRC_XOR_OUT);
}

bool ammr_e2e_crc_ok(uint16_t data_id, const uint8_t payload[8])
{
    return payload[0] == ammr_e2e_crc(data_id, payload);
}

uint8_t ammr_e2e_counter_of(const uint8_t payload[8])
{
    return (uint8_t)(payload[1] & 0x0Fu);
}

void ammr_e2e_write(uint8_t payload[8], uint16_t data_id, uint8_t counter)
{
    payload[1] = (uint8_t)((payload[1] & 0xF0u) | (counter & 0x0Fu));
    payload[0] = ammr_e2e_crc(data_id, payload);
}

void ammr_e2e_sender_init(ammr_e2e_sender_t *sender)
{
    sender->counter = 0u;
}

uint8_t ammr_e2e_protect(ammr_e2e_sender_t *sender, uint16_t data_id, uint8_t payload[8])
{
    uint8_t counter = (uint8_t)(sender->counter % AMMR_E2E_COUNTER_MODULUS);

    ammr_e2e_write(payload, data_id, counter);
    sender->counter = (uint8_t)((counter + 1u) % AMMR_E2E_COUNTER_MODULUS);

    return counter;
}

void ammr_e2e_checker_init_with(ammr_e2e_checker_t *checker, uint8_t modulus, uint8_t max_delta,
                                uint8_t sync_frames, uint32_t timeout_ms)
{
    checker->modulus = modulus;
    checker->max_delta = max_delta;
    checker->sync_frames = sync_frames;
    checker->timeout_ms = timeout_ms;
    checker->resync = true;
    checker->period_ms = 0u;
    checker->fresh_tol_ms = 0u;
    checker->has_ref = false;
    checker->ref_ms = 0u;
    checker->has_last = false;
    checker->last_counter = 0u;
    checker->has_time = false;
    checker->last_ms = 0u;
    checker->sync_left = 0u;
    checker->timed_out = false;
    checker->status = AMMR_E2E_NONE;
    checker->last_lost = 0u;
    checker->accepted = 0u;
    checker->lost = 0u;
    checker->repeated = 0u;
    checker->wrong_sequence = 0u;
    checker->sync = 0u;
    checker->crc_errors = 0u;
    checker->timeouts = 0u;
}

void ammr_e2e_checker_init(ammr_e2e_checker_t *checker, uint32_t timeout_ms)
{
    ammr_e2e_checker_init_with(checker, (uint8_t)AMMR_E2E_COUNTER_MODULUS, (uint8_t)AMMR_E2E_MAX_DELTA_COUNTER,
                               (uint8_t)AMMR_E2E_SYNC_FRAMES, timeout_ms);
}

bool ammr_e2e_checker_init_for(ammr_e2e_checker_t *checker, uint32_t frame_id)
{
    int32_t max_delta = ammr_e2e_max_delta_of(frame_id);
    int32_t timeout_ms = ammr_e2e_timeout_ms_of(frame_id);

    if (max_delta < 0 || timeout_ms < 0) {
        return false;
    }
    ammr_e2e_checker_init_with(checker, (uint8_t)AMMR_E2E_COUNTER_MODULUS, (uint8_t)max_delta,
                               (uint8_t)AMMR_E2E_SYNC_FRAMES, (uint32_t)timeout_ms);
    checker->resync = ammr_e2e_resync_of(frame_id) != 0;
    ammr_e2e_checker_set_freshness(checker, (uint32_t)ammr_e2e_fresh_period_ms_of(frame_id),
                                   (uint32_t)ammr_e2e_fresh_tol_ms_of(frame_id));
    return true;
}

void ammr_e2e_checker_set_freshness(ammr_e2e_checker_t *checker, uint32_t period_ms, uint32_t tol_ms)
{
    checker->period_ms = period_ms;
    checker->fresh_tol_ms = tol_ms;
    checker->has_ref = false;
}

void ammr_e2e_checker_set_resync(ammr_e2e_checker_t *checker, bool resync)
{
    checker->resync = resync;
}

void ammr_e2e_checker_reset(ammr_e2e_checker_t *checker)
{
    checker->has_last = false;
    checker->has_ref = false;
    checker->sync_left = 0u;
}

static bool expired(const ammr_e2e_checker_t *checker, uint32_t now_ms)
{
    return (checker->timeout_ms != 0u) && checker->has_time
           && ((uint32_t)(now_ms - checker->last_ms) > checker->timeout_ms);
}

ammr_e2e_status_t ammr_e2e_check(ammr_e2e_checker_t *checker, uint8_t counter, uint32_t now_ms)
{
    ammr_e2e_status_t status;

    checker->last_lost = 0u;
    if (!checker->has_last || expired(checker, now_ms)) {
        status = AMMR_E2E_INITIAL;
        checker->sync_left = 0u; /* a fresh start: a resynchronisation from before the silence is void */
    } else {
        /* A modulus of 0 would divide by zero; it is a configuration error, treated as the spec's. */
        unsigned int modulus = (checker->modulus != 0u) ? checker->modulus : (unsigned int)AMMR_E2E_COUNTER_MODULUS;
        unsigned int delta = ((unsigned int)counter % modulus + modulus
                              - (unsigned int)checker->last_counter % modulus) % modulus;

        if (delta == 0u) {
            checker->repeated++;
            checker->status = AMMR_E2E_REPEATED;
            return AMMR_E2E_REPEATED;
        }
        if (checker->period_ms != 0u && checker->has_ref && delta <= checker->max_delta) {
            /* Freshness: sooner than the sender's schedule allows is a stale copy. */
            int64_t since = (int64_t)(int32_t)(now_ms - checker->ref_ms);
            int64_t quiet = (int64_t)(int32_t)(now_ms - checker->last_ms);
            if (since < (int64_t)delta * (int64_t)checker->period_ms - (int64_t)checker->fresh_tol_ms
                && quiet <= 2 * (int64_t)checker->period_ms + (int64_t)checker->fresh_tol_ms) {
                checker->wrong_sequence++;
                checker->status = AMMR_E2E_WRONG_SEQUENCE;
                return AMMR_E2E_WRONG_SEQUENCE;
            }
        }
        if (delta > checker->max_delta) {
            checker->wrong_sequence++;
            if (!checker->resync) {
                checker->status = AMMR_E2E_WRONG_SEQUENCE;
                return AMMR_E2E_WRONG_SEQUENCE;
            }
            checker->last_lost = (uint8_t)(delta - 1u);
            checker->last_counter = counter;
            checker->has_ref = false;
            checker->sync_left = checker->sync_frames;
            checker->status = AMMR_E2E_WRONG_SEQUENCE;
            return AMMR_E2E_WRONG_SEQUENCE;
        }
        if (checker->sync_left != 0u) {
            if (delta == 1u) {
                checker->sync_left--;
            } else {
                checker->sync_left = checker->sync_frames;
            }
            checker->sync++;
            checker->last_counter = counter;
            checker->status = AMMR_E2E_SYNC;
            return AMMR_E2E_SYNC;
        }
        if (delta == 1u) {
            status = AMMR_E2E_OK;
        } else {
            status = AMMR_E2E_OK_SOME_LOST;
            checker->last_lost = (uint8_t)(delta - 1u);
            checker->lost += delta - 1u;
        }
    }
    if (checker->period_ms != 0u) {
        if (status == AMMR_E2E_INITIAL || !checker->has_ref) {
            checker->ref_ms = now_ms;
        } else {
            unsigned int modulus = (checker->modulus != 0u) ? checker->modulus : (unsigned int)AMMR_E2E_COUNTER_MODULUS;
            unsigned int step = ((unsigned int)counter % modulus + modulus
                                 - (unsigned int)checker->last_counter % modulus) % modulus;
            uint32_t next = checker->ref_ms + (uint32_t)step * checker->period_ms;
            checker->ref_ms = ((int32_t)(next - now_ms) < 0) ? next : now_ms;
        }
        checker->has_ref = true;
    }
    checker->has_last = true;
    checker->last_counter = counter;
    checker->has_time = true;
    checker->last_ms = now_ms;
    checker->timed_out = false;
    checker->accepted++;
    checker->status = status;

    return status;
}

ammr_e2e_status_t ammr_e2e_crc_error(ammr_e2e_checker_t *checker)
{
    checker->crc_errors++;
    checker->status = AMMR_E2E_CRC_ERROR;

    return AMMR_E2E_CRC_ERROR;
}

ammr_e2e_status_t ammr_e2e_receive(ammr_e2e_checker_t *checker, uint16_t data_id,
                                   const uint8_t payload[8], uint32_t now_ms)
{
    /* A counter of 15 is not a Profile 1 frame (E2E_P01Check rejects it like a bad CRC). */
    if (!ammr_e2e_crc_ok(data_id, payload) || ammr_e2e_counter_of(payload) >= AMMR_E2E_COUNTER_MODULUS) {
        return ammr_e2e_crc_error(checker);
    }

    return ammr_e2e_check(checker, ammr_e2e_counter_of(payload), now_ms);
}

ammr_e2e_status_t ammr_e2e_poll(ammr_e2e_checker_t *checker, uint32_t now_ms)
{
    if (expired(checker, now_ms)) {
        if (!checker->timed_out) {
            checker->timed_out = true;
            checker->timeouts++;
        }
        checker->status = AMMR_E2E_NO_NEW_DATA;
        return AMMR_E2E_NO_NEW_DATA;
    }

    return AMMR_E2E_NONE;
}
