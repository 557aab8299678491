/* Protocol core of the dissect energy switch; see de_protocol.h and firmware/README.md. */
#include "de_protocol.h"

uint16_t de_crc16(const uint8_t *data, size_t n) {
    uint16_t crc = 0xFFFFu;
    size_t i;
    for (i = 0; i < n; i++) {
        int bit;
        crc ^= (uint16_t)((uint16_t)data[i] << 8);
        for (bit = 0; bit < 8; bit++) {
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
        }
    }
    return crc;
}

size_t de_encode(uint8_t seq, uint8_t cmd, const uint8_t *payload, uint8_t len, uint8_t *out, size_t out_cap) {
    size_t total = DE_FRAME_OVERHEAD + (size_t)len;
    uint16_t crc;
    uint8_t i;
    if (len > DE_MAX_PAYLOAD || out_cap < total) {
        return 0;
    }
    out[0] = DE_SYNC;
    out[1] = seq;
    out[2] = cmd;
    out[3] = len;
    for (i = 0; i < len; i++) {
        out[4 + i] = payload[i];
    }
    crc = de_crc16(out + 1, 3u + (size_t)len);
    out[4 + len] = (uint8_t)(crc >> 8);
    out[5 + len] = (uint8_t)(crc & 0xFFu);
    return total;
}

static void all_off(de_core *c) {
    c->out.monopolar = false;
    c->out.bipolar = false;
}

/* Energy off, and the fault latched unless one is latched already (the first reason is kept). */
static void force_off(de_core *c, de_fault why) {
    all_off(c);
    if (c->fault == DE_FAULT_NONE) {
        c->fault = why;
    }
}

void de_init(de_core *c, bool legacy_enabled, uint32_t now_ms) {
    all_off(c);
    c->fault = DE_FAULT_POWER_UP;
    c->pedal = false;
    c->legacy_enabled = legacy_enabled;
    c->safe_mode = false;
    c->watchdog_ms = DE_WATCHDOG_DEFAULT_MS;
    c->last_refresh_ms = now_ms;
    c->synced = false;
    c->expected_seq = 0;
    c->in_frame = false;
    c->len = 0;
    c->frame_start_ms = now_ms;
}

void de_set_pedal(de_core *c, bool pressed) { c->pedal = pressed; }

de_outputs de_get_outputs(const de_core *c) { return c->out; }

void de_tick(de_core *c, uint32_t now_ms) {
    if (c->in_frame && (uint32_t)(now_ms - c->frame_start_ms) > DE_FRAME_TIMEOUT_MS) {
        c->in_frame = false;
        c->len = 0;
        force_off(c, DE_FAULT_TRUNCATED);
    }
    /* The legacy protocol has no refresh, so the watchdog guards the safe protocol only. */
    if (c->safe_mode && (c->out.monopolar || c->out.bipolar) &&
        (uint32_t)(now_ms - c->last_refresh_ms) >= c->watchdog_ms) {
        force_off(c, DE_FAULT_WATCHDOG);
    }
}

static size_t status_reply(const de_core *c, uint8_t seq, uint8_t *reply, size_t cap) {
    uint8_t p[DE_STATUS_LEN];
    p[0] = c->pedal ? 1u : 0u;
    p[1] = (uint8_t)((c->out.monopolar ? DE_OUT_MONOPOLAR : 0u) | (c->out.bipolar ? DE_OUT_BIPOLAR : 0u));
    p[2] = (uint8_t)c->fault;
    p[3] = (uint8_t)(c->watchdog_ms & 0xFFu);
    p[4] = (uint8_t)(c->watchdog_ms >> 8);
    return de_encode(seq, DE_REPLY_STATUS, p, DE_STATUS_LEN, reply, cap);
}

/* ON for one mode: refused in fault, both-modes fault if the other mode is on, else a refresh. */
static void turn_on(de_core *c, bool monopolar, uint32_t now_ms) {
    bool other_on = monopolar ? c->out.bipolar : c->out.monopolar;
    if (c->fault != DE_FAULT_NONE) {
        all_off(c);
        return;
    }
    if (other_on) {
        force_off(c, DE_FAULT_BOTH_MODES);
        return;
    }
    c->out.monopolar = monopolar;
    c->out.bipolar = !monopolar;
    c->last_refresh_ms = now_ms;
}

static void execute(de_core *c, uint8_t cmd, const uint8_t *payload, uint8_t len, uint32_t now_ms) {
    uint8_t want_len = (cmd == DE_CMD_SET_WATCHDOG) ? 2u : 0u;
    switch (cmd) {
    case DE_CMD_HELLO:
    case DE_CMD_STATUS:
    case DE_CMD_OFF:
    case DE_CMD_MONOPOLAR_ON:
    case DE_CMD_BIPOLAR_ON:
    case DE_CMD_SET_WATCHDOG:
        break;
    default:
        force_off(c, DE_FAULT_UNKNOWN_COMMAND);
        return;
    }
    if (len != want_len) {
        force_off(c, DE_FAULT_BAD_LENGTH);
        return;
    }
    switch (cmd) {
    case DE_CMD_HELLO:
        all_off(c);
        c->fault = DE_FAULT_NONE;
        c->watchdog_ms = DE_WATCHDOG_DEFAULT_MS;
        break;
    case DE_CMD_OFF:
        all_off(c);
        break;
    case DE_CMD_MONOPOLAR_ON:
        turn_on(c, true, now_ms);
        break;
    case DE_CMD_BIPOLAR_ON:
        turn_on(c, false, now_ms);
        break;
    case DE_CMD_SET_WATCHDOG: {
        uint16_t ms = (uint16_t)(payload[0] | ((uint16_t)payload[1] << 8));
        if (ms < DE_WATCHDOG_MIN_MS || ms > DE_WATCHDOG_MAX_MS) {
            force_off(c, DE_FAULT_BAD_VALUE);
        } else {
            c->watchdog_ms = ms;
        }
        break;
    }
    default: /* DE_CMD_STATUS: nothing changes */
        break;
    }
}

/* A complete frame in c->buf: checksum, sequence number, then the command. */
static void process_frame(de_core *c, uint32_t now_ms) {
    uint8_t seq = c->buf[1];
    uint8_t cmd = c->buf[2];
    uint8_t len = c->buf[3];
    uint16_t crc = (uint16_t)(((uint16_t)c->buf[4 + len] << 8) | c->buf[5 + len]);
    if (de_crc16(c->buf + 1, 3u + (size_t)len) != crc) {
        force_off(c, DE_FAULT_BAD_CHECKSUM);
        return;
    }
    c->safe_mode = true;
    if (cmd == DE_CMD_HELLO) {
        c->synced = true;
    } else if (!c->synced || seq != c->expected_seq) {
        c->synced = false;
        force_off(c, DE_FAULT_SEQUENCE);
        return;
    }
    c->expected_seq = (uint8_t)(seq + 1u);
    execute(c, cmd, c->buf + 4, len, now_ms);
}

static size_t legacy_byte(de_core *c, uint8_t byte, uint8_t *reply, size_t cap) {
    switch (byte) {
    case 'R':
        if (cap < 1) {
            return 0;
        }
        reply[0] = c->pedal ? (uint8_t)'1' : (uint8_t)'0';
        return 1;
    case 'H':
        c->out.monopolar = true;
        c->out.bipolar = false;
        return 0;
    case 'L':
        all_off(c);
        return 0;
    case '\r':
    case '\n':
        return 0;
    default:
        force_off(c, DE_FAULT_STRAY_BYTE);
        return 0;
    }
}

size_t de_receive(de_core *c, uint8_t byte, uint32_t now_ms, uint8_t *reply, size_t reply_cap) {
    size_t cap = reply_cap >= DE_REPLY_MAX ? reply_cap : 0u;
    /* Time first: a refresh that arrives after the watchdog expired must not revive energy. */
    de_tick(c, now_ms);
    if (!c->in_frame) {
        if (byte == DE_SYNC) {
            c->in_frame = true;
            c->buf[0] = byte;
            c->len = 1;
            c->frame_start_ms = now_ms;
            return 0;
        }
        if (c->legacy_enabled && !c->safe_mode) {
            return legacy_byte(c, byte, reply, cap);
        }
        force_off(c, DE_FAULT_STRAY_BYTE);
        return 0;
    }
    c->buf[c->len++] = byte;
    if (c->len == 4u && c->buf[3] > DE_MAX_PAYLOAD) {
        c->in_frame = false;
        c->len = 0;
        force_off(c, DE_FAULT_BAD_LENGTH);
        return status_reply(c, c->buf[1], reply, cap);
    }
    if (c->len >= 4u && c->len == DE_FRAME_OVERHEAD + (size_t)c->buf[3]) {
        c->in_frame = false;
        c->len = 0;
        process_frame(c, now_ms);
        return status_reply(c, c->buf[1], reply, cap);
    }
    return 0;
}
