/*
 * Protocol core of the dissect energy switch: frame parser, CRC-16, sequence numbers, watchdog,
 * and the seed authors' single-byte legacy protocol. Plain C99, no I/O and no clock: the caller
 * passes every received byte and the time in milliseconds, writes the reply bytes it gets back to
 * the serial port, and writes `de_get_outputs()` to the output pins. The same code runs on the
 * Arduino (dissect_energy.ino), in the host unit tests and in the host simulator.
 *
 * Safe frame (both directions):
 *   0xA5 | seq | cmd | len | payload[len] (len <= 8) | crc_hi | crc_lo
 * crc = CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) over seq, cmd, len and the payload.
 * See firmware/README.md for the commands, the status reply and the fault rules.
 */
#ifndef DE_PROTOCOL_H
#define DE_PROTOCOL_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define DE_SYNC 0xA5u
#define DE_MAX_PAYLOAD 8u
/* sync, seq, cmd, len, crc_hi, crc_lo */
#define DE_FRAME_OVERHEAD 6u
#define DE_MAX_FRAME (DE_FRAME_OVERHEAD + DE_MAX_PAYLOAD)
/* A reply buffer of this size always fits the reply to one byte. */
#define DE_REPLY_MAX DE_MAX_FRAME

/* Host -> firmware commands. */
#define DE_CMD_HELLO 0x01u
#define DE_CMD_STATUS 0x02u
#define DE_CMD_OFF 0x10u
#define DE_CMD_MONOPOLAR_ON 0x11u
#define DE_CMD_BIPOLAR_ON 0x12u
#define DE_CMD_SET_WATCHDOG 0x20u
/* Firmware -> host: the one reply, to every complete frame. */
#define DE_REPLY_STATUS 0x80u
#define DE_STATUS_LEN 5u

#define DE_WATCHDOG_DEFAULT_MS 100u
#define DE_WATCHDOG_MIN_MS 10u
#define DE_WATCHDOG_MAX_MS 1000u
/* A frame must be complete this long after its sync byte (14 bytes take 2.4 ms at 57600 baud). */
#define DE_FRAME_TIMEOUT_MS 20u

/* Output mask bits in the status reply. */
#define DE_OUT_MONOPOLAR 0x01u
#define DE_OUT_BIPOLAR 0x02u

/* Why energy was forced off. Latched (the first one wins) until HELLO; ON is refused meanwhile. */
typedef enum {
    DE_FAULT_NONE = 0,
    DE_FAULT_POWER_UP = 1,
    DE_FAULT_WATCHDOG = 2,
    DE_FAULT_BAD_CHECKSUM = 3,
    DE_FAULT_BAD_LENGTH = 4,
    DE_FAULT_UNKNOWN_COMMAND = 5,
    DE_FAULT_SEQUENCE = 6,
    DE_FAULT_BOTH_MODES = 7,
    DE_FAULT_BAD_VALUE = 8,
    DE_FAULT_TRUNCATED = 9,
    DE_FAULT_STRAY_BYTE = 10
} de_fault;

/* What the shell writes to the output pins. Never both true. */
typedef struct {
    bool monopolar;
    bool bipolar;
} de_outputs;

typedef struct {
    de_outputs out;
    de_fault fault;
    bool pedal;
    bool legacy_enabled;
    /* Latched by the first frame with a good checksum: legacy bytes are stray from then on. */
    bool safe_mode;
    uint16_t watchdog_ms;
    uint32_t last_refresh_ms;
    /* False until HELLO, and again after a sequence fault. */
    bool synced;
    uint8_t expected_seq;
    /* Frame being received. */
    bool in_frame;
    uint8_t buf[DE_MAX_FRAME];
    size_t len;
    uint32_t frame_start_ms;
} de_core;

/* Power-up: energy off, fault POWER_UP, watchdog at its default. */
void de_init(de_core *c, bool legacy_enabled, uint32_t now_ms);

/*
 * Feeds one received byte at time `now_ms`. Writes the reply (if any) to `reply` and returns its
 * length; `reply_cap` must be at least DE_REPLY_MAX or no reply is written.
 */
size_t de_receive(de_core *c, uint8_t byte, uint32_t now_ms, uint8_t *reply, size_t reply_cap);

/* Call at least every millisecond or so: the watchdog and the frame timeout. */
void de_tick(de_core *c, uint32_t now_ms);

void de_set_pedal(de_core *c, bool pressed);
de_outputs de_get_outputs(const de_core *c);

uint16_t de_crc16(const uint8_t *data, size_t n);

/* Writes one frame to `out` and returns its length, or 0 if it does not fit or len > 8. */
size_t de_encode(uint8_t seq, uint8_t cmd, const uint8_t *payload, uint8_t len, uint8_t *out, size_t out_cap);

#ifdef __cplusplus
}
#endif

#endif
