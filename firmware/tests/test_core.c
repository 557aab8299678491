/* Host unit tests of the protocol core. Exit status 0 when every check passes. */
#include <stdio.h>
#include <string.h>

#include "de_protocol.h"

static int failures = 0;
static int checks = 0;

#define CHECK(cond)                                                                                                    \
    do {                                                                                                               \
        checks++;                                                                                                      \
        if (!(cond)) {                                                                                                 \
            failures++;                                                                                                \
            fprintf(stderr, "%s:%d: %s: check failed: %s\n", __FILE__, __LINE__, __func__, #cond);                    \
        }                                                                                                              \
    } while (0)

/* The test rig: a core, its clock, the next sequence number and the last reply. */
typedef struct {
    de_core core;
    uint32_t now_ms;
    uint8_t seq;
    uint8_t reply[DE_REPLY_MAX];
    size_t reply_len;
} rig;

static int both_on(const rig *r) {
    de_outputs o = de_get_outputs(&r->core);
    return o.monopolar && o.bipolar;
}

static void feed(rig *r, const uint8_t *bytes, size_t n) {
    size_t i;
    r->reply_len = 0;
    for (i = 0; i < n; i++) {
        size_t got = de_receive(&r->core, bytes[i], r->now_ms, r->reply, sizeof r->reply);
        if (got > 0) {
            r->reply_len = got;
        }
        CHECK(!both_on(r));
    }
}

static void send_seq(rig *r, uint8_t seq, uint8_t cmd, const uint8_t *payload, uint8_t len) {
    uint8_t frame[DE_MAX_FRAME];
    size_t n = de_encode(seq, cmd, payload, len, frame, sizeof frame);
    CHECK(n == DE_FRAME_OVERHEAD + len);
    feed(r, frame, n);
}

static void send(rig *r, uint8_t cmd, const uint8_t *payload, uint8_t len) {
    send_seq(r, r->seq, cmd, payload, len);
    r->seq = (uint8_t)(r->seq + 1u);
}

/* Runs the clock to `until_ms`, ticking every millisecond. */
static void run_to(rig *r, uint32_t until_ms) {
    while (r->now_ms < until_ms) {
        r->now_ms++;
        de_tick(&r->core, r->now_ms);
        CHECK(!both_on(r));
    }
}

static void start(rig *r, bool legacy) {
    memset(r, 0, sizeof *r);
    r->now_ms = 1000;
    r->seq = 7;
    de_init(&r->core, legacy, r->now_ms);
}

/* Powered up and greeted: synced, no fault. */
static void start_safe(rig *r) {
    start(r, true);
    send(r, DE_CMD_HELLO, NULL, 0);
}

static void start_monopolar(rig *r) {
    start_safe(r);
    send(r, DE_CMD_MONOPOLAR_ON, NULL, 0);
    CHECK(de_get_outputs(&r->core).monopolar);
}

static int is_off(const rig *r) {
    de_outputs o = de_get_outputs(&r->core);
    return !o.monopolar && !o.bipolar;
}

/* The status reply in r->reply: its fields, after checking its frame. */
typedef struct {
    uint8_t seq, pedal, outputs, fault;
    uint16_t watchdog_ms;
} status;

static status last_status(const rig *r) {
    status s;
    memset(&s, 0xFF, sizeof s);
    CHECK(r->reply_len == DE_FRAME_OVERHEAD + DE_STATUS_LEN);
    if (r->reply_len != DE_FRAME_OVERHEAD + DE_STATUS_LEN) {
        return s;
    }
    CHECK(r->reply[0] == DE_SYNC);
    CHECK(r->reply[2] == DE_REPLY_STATUS);
    CHECK(r->reply[3] == DE_STATUS_LEN);
    CHECK(de_crc16(r->reply + 1, 3u + DE_STATUS_LEN) == (uint16_t)((r->reply[9] << 8) | r->reply[10]));
    s.seq = r->reply[1];
    s.pedal = r->reply[4];
    s.outputs = r->reply[5];
    s.fault = r->reply[6];
    s.watchdog_ms = (uint16_t)(r->reply[7] | (r->reply[8] << 8));
    return s;
}

static void test_crc_check_value(void) {
    const uint8_t digits[] = "123456789";
    CHECK(de_crc16(digits, 9) == 0x29B1u);
    CHECK(de_crc16(digits, 0) == 0xFFFFu);
}

static void test_encode_layout(void) {
    uint8_t frame[DE_MAX_FRAME];
    uint8_t payload[2] = {0x2C, 0x01};
    uint8_t nine[9] = {0};
    size_t n = de_encode(3, DE_CMD_SET_WATCHDOG, payload, 2, frame, sizeof frame);
    CHECK(n == 8);
    CHECK(frame[0] == 0xA5 && frame[1] == 3 && frame[2] == 0x20 && frame[3] == 2);
    CHECK(frame[4] == 0x2C && frame[5] == 0x01);
    CHECK(de_crc16(frame + 1, 5) == (uint16_t)((frame[6] << 8) | frame[7]));
    CHECK(de_encode(0, DE_CMD_STATUS, nine, 9, frame, sizeof frame) == 0);
    CHECK(de_encode(0, DE_CMD_STATUS, NULL, 0, frame, 5) == 0);
}

static void test_power_up_is_off_and_refuses_on_until_hello(void) {
    rig r;
    status s;
    start(&r, true);
    CHECK(is_off(&r));
    CHECK(r.core.fault == DE_FAULT_POWER_UP);
    CHECK(r.core.watchdog_ms == DE_WATCHDOG_DEFAULT_MS);
    send(&r, DE_CMD_MONOPOLAR_ON, NULL, 0);
    CHECK(is_off(&r));
    s = last_status(&r);
    CHECK(s.fault == DE_FAULT_POWER_UP);
    CHECK(s.outputs == 0);
    send(&r, DE_CMD_HELLO, NULL, 0);
    s = last_status(&r);
    CHECK(s.fault == DE_FAULT_NONE && s.outputs == 0 && s.watchdog_ms == 100);
    send(&r, DE_CMD_MONOPOLAR_ON, NULL, 0);
    s = last_status(&r);
    CHECK(s.outputs == DE_OUT_MONOPOLAR && s.fault == DE_FAULT_NONE);
}

static void test_status_reply_echoes_seq_and_reports_pedal(void) {
    rig r;
    status s;
    start_safe(&r);
    de_set_pedal(&r.core, true);
    send_seq(&r, 8, DE_CMD_STATUS, NULL, 0);
    s = last_status(&r);
    CHECK(s.seq == 8 && s.pedal == 1 && s.outputs == 0 && s.fault == DE_FAULT_NONE);
    de_set_pedal(&r.core, false);
    send_seq(&r, 9, DE_CMD_BIPOLAR_ON, NULL, 0);
    s = last_status(&r);
    CHECK(s.seq == 9 && s.pedal == 0 && s.outputs == DE_OUT_BIPOLAR);
}

static void test_refresh_keeps_energy_on(void) {
    rig r;
    uint32_t t;
    start_monopolar(&r);
    /* Refresh every 90 ms (watchdog 100 ms) for ten seconds. */
    for (t = r.now_ms + 90; t < 11000; t += 90) {
        run_to(&r, t);
        CHECK(de_get_outputs(&r.core).monopolar);
        send(&r, DE_CMD_MONOPOLAR_ON, NULL, 0);
    }
    CHECK(de_get_outputs(&r.core).monopolar);
    CHECK(r.core.fault == DE_FAULT_NONE);
}

static void test_status_queries_do_not_refresh(void) {
    rig r;
    uint32_t t, end;
    start_monopolar(&r);
    end = r.now_ms + 200;
    for (t = r.now_ms + 20; t <= end; t += 20) {
        run_to(&r, t);
        send(&r, DE_CMD_STATUS, NULL, 0);
    }
    CHECK(is_off(&r));
    CHECK(r.core.fault == DE_FAULT_WATCHDOG);
}

static void test_watchdog_expiry_switches_off_and_latches(void) {
    rig r;
    uint32_t on_at;
    status s;
    start_monopolar(&r);
    on_at = r.now_ms;
    run_to(&r, on_at + 99);
    CHECK(de_get_outputs(&r.core).monopolar);
    run_to(&r, on_at + 100);
    CHECK(is_off(&r));
    CHECK(r.core.fault == DE_FAULT_WATCHDOG);
    /* A late refresh does not revive it, nor does the other mode. */
    send(&r, DE_CMD_MONOPOLAR_ON, NULL, 0);
    CHECK(is_off(&r));
    send(&r, DE_CMD_BIPOLAR_ON, NULL, 0);
    CHECK(is_off(&r));
    s = last_status(&r);
    CHECK(s.fault == DE_FAULT_WATCHDOG);
    send(&r, DE_CMD_HELLO, NULL, 0);
    send(&r, DE_CMD_BIPOLAR_ON, NULL, 0);
    CHECK(de_get_outputs(&r.core).bipolar);
}

static void test_late_refresh_without_tick_does_not_revive(void) {
    rig r;
    start_monopolar(&r);
    /* No tick in between: the byte handler checks the clock first. */
    r.now_ms += 150;
    send(&r, DE_CMD_MONOPOLAR_ON, NULL, 0);
    CHECK(is_off(&r));
    CHECK(r.core.fault == DE_FAULT_WATCHDOG);
}

static void test_watchdog_is_configurable(void) {
    rig r;
    uint8_t ms300[2] = {0x2C, 0x01};
    uint32_t on_at;
    status s;
    start_safe(&r);
    send(&r, DE_CMD_SET_WATCHDOG, ms300, 2);
    s = last_status(&r);
    CHECK(s.watchdog_ms == 300 && s.fault == DE_FAULT_NONE);
    send(&r, DE_CMD_MONOPOLAR_ON, NULL, 0);
    on_at = r.now_ms;
    run_to(&r, on_at + 299);
    CHECK(de_get_outputs(&r.core).monopolar);
    run_to(&r, on_at + 300);
    CHECK(is_off(&r) && r.core.fault == DE_FAULT_WATCHDOG);
    /* HELLO restores the default. */
    send(&r, DE_CMD_HELLO, NULL, 0);
    CHECK(r.core.watchdog_ms == DE_WATCHDOG_DEFAULT_MS);
}

static void test_watchdog_out_of_range_is_a_fault(void) {
    uint8_t values[2][2] = {{9, 0}, {0xE9, 0x03}}; /* 9 ms and 1001 ms */
    int i;
    for (i = 0; i < 2; i++) {
        rig r;
        start_monopolar(&r);
        send(&r, DE_CMD_SET_WATCHDOG, values[i], 2);
        CHECK(is_off(&r));
        CHECK(r.core.fault == DE_FAULT_BAD_VALUE);
        CHECK(r.core.watchdog_ms == DE_WATCHDOG_DEFAULT_MS);
    }
}

static void test_bad_checksum_switches_off(void) {
    rig r;
    uint8_t frame[DE_MAX_FRAME];
    size_t n;
    status s;
    start_monopolar(&r);
    n = de_encode(r.seq, DE_CMD_MONOPOLAR_ON, NULL, 0, frame, sizeof frame);
    frame[n - 1] ^= 0x01u;
    feed(&r, frame, n);
    CHECK(is_off(&r));
    s = last_status(&r);
    CHECK(s.fault == DE_FAULT_BAD_CHECKSUM && s.outputs == 0);
    /* A corrupted command byte is caught by the checksum too. */
    start_monopolar(&r);
    n = de_encode(r.seq, DE_CMD_MONOPOLAR_ON, NULL, 0, frame, sizeof frame);
    frame[2] = DE_CMD_BIPOLAR_ON;
    feed(&r, frame, n);
    CHECK(is_off(&r) && r.core.fault == DE_FAULT_BAD_CHECKSUM);
}

static void test_bad_length_switches_off(void) {
    rig r;
    uint8_t too_long[4] = {DE_SYNC, 0, DE_CMD_STATUS, 9};
    uint8_t one = 1;
    status s;
    start_monopolar(&r);
    feed(&r, too_long, 4);
    CHECK(is_off(&r));
    s = last_status(&r);
    CHECK(s.fault == DE_FAULT_BAD_LENGTH);
    /* The parser is back in step: the next frame is read as a frame. */
    CHECK(!r.core.in_frame);
    /* A payload on a command that takes none. */
    start_monopolar(&r);
    send(&r, DE_CMD_MONOPOLAR_ON, &one, 1);
    CHECK(is_off(&r) && r.core.fault == DE_FAULT_BAD_LENGTH);
    /* SET_WATCHDOG with one byte instead of two. */
    start_monopolar(&r);
    send(&r, DE_CMD_SET_WATCHDOG, &one, 1);
    CHECK(is_off(&r) && r.core.fault == DE_FAULT_BAD_LENGTH);
}

static void test_unknown_command_switches_off(void) {
    rig r;
    start_monopolar(&r);
    send(&r, 0x13, NULL, 0);
    CHECK(is_off(&r));
    CHECK(r.core.fault == DE_FAULT_UNKNOWN_COMMAND);
    /* A host that sends our reply code as a command. */
    start_monopolar(&r);
    send(&r, DE_REPLY_STATUS, NULL, 0);
    CHECK(is_off(&r) && r.core.fault == DE_FAULT_UNKNOWN_COMMAND);
}

static void test_out_of_order_sequence_switches_off(void) {
    rig r;
    /* Skipped number. */
    start_monopolar(&r);
    send_seq(&r, (uint8_t)(r.seq + 1u), DE_CMD_MONOPOLAR_ON, NULL, 0);
    CHECK(is_off(&r) && r.core.fault == DE_FAULT_SEQUENCE);
    /* Repeated number (a replayed frame). */
    start_monopolar(&r);
    send_seq(&r, (uint8_t)(r.seq - 1u), DE_CMD_MONOPOLAR_ON, NULL, 0);
    CHECK(is_off(&r) && r.core.fault == DE_FAULT_SEQUENCE);
    /* After a sequence fault even the right number is refused until HELLO. */
    send_seq(&r, r.seq, DE_CMD_MONOPOLAR_ON, NULL, 0);
    CHECK(is_off(&r) && r.core.fault == DE_FAULT_SEQUENCE);
    send(&r, DE_CMD_HELLO, NULL, 0);
    send(&r, DE_CMD_MONOPOLAR_ON, NULL, 0);
    CHECK(de_get_outputs(&r.core).monopolar);
}

static void test_sequence_wraps(void) {
    rig r;
    int i;
    start(&r, true);
    r.seq = 250;
    send(&r, DE_CMD_HELLO, NULL, 0);
    for (i = 0; i < 10; i++) {
        send(&r, DE_CMD_MONOPOLAR_ON, NULL, 0);
    }
    CHECK(r.seq == 5);
    CHECK(de_get_outputs(&r.core).monopolar && r.core.fault == DE_FAULT_NONE);
}

static void test_truncated_frame_switches_off(void) {
    rig r;
    uint8_t frame[DE_MAX_FRAME];
    size_t n;
    start_monopolar(&r);
    n = de_encode(r.seq, DE_CMD_MONOPOLAR_ON, NULL, 0, frame, sizeof frame);
    feed(&r, frame, n - 2);
    CHECK(de_get_outputs(&r.core).monopolar);
    run_to(&r, r.now_ms + DE_FRAME_TIMEOUT_MS + 1);
    CHECK(is_off(&r) && r.core.fault == DE_FAULT_TRUNCATED);
    CHECK(!r.core.in_frame);
}

static void test_stray_byte_in_safe_mode_switches_off(void) {
    rig r;
    uint8_t h = 'H';
    start_monopolar(&r);
    feed(&r, &h, 1);
    CHECK(is_off(&r) && r.core.fault == DE_FAULT_STRAY_BYTE);
}

static void test_first_fault_is_kept(void) {
    rig r;
    start_monopolar(&r);
    run_to(&r, r.now_ms + 200);
    send(&r, 0x77, NULL, 0);
    CHECK(r.core.fault == DE_FAULT_WATCHDOG);
}

static void test_both_modes_switches_everything_off(void) {
    rig r;
    status s;
    start_monopolar(&r);
    send(&r, DE_CMD_BIPOLAR_ON, NULL, 0);
    CHECK(is_off(&r));
    s = last_status(&r);
    CHECK(s.fault == DE_FAULT_BOTH_MODES && s.outputs == 0);
    /* Changing mode goes through off. */
    start_monopolar(&r);
    send(&r, DE_CMD_OFF, NULL, 0);
    send(&r, DE_CMD_BIPOLAR_ON, NULL, 0);
    s = last_status(&r);
    CHECK(s.outputs == DE_OUT_BIPOLAR && s.fault == DE_FAULT_NONE);
}

static void test_off_always_works(void) {
    rig r;
    status s;
    start_monopolar(&r);
    send(&r, DE_CMD_OFF, NULL, 0);
    s = last_status(&r);
    CHECK(s.outputs == 0 && s.fault == DE_FAULT_NONE);
    /* In fault, off is still answered (and energy stays off). */
    start(&r, true);
    send(&r, DE_CMD_OFF, NULL, 0);
    s = last_status(&r);
    CHECK(s.outputs == 0 && s.fault == DE_FAULT_POWER_UP);
}

static void test_legacy_protocol(void) {
    rig r;
    uint8_t b;
    start(&r, true);
    b = 'R';
    feed(&r, &b, 1);
    CHECK(r.reply_len == 1 && r.reply[0] == '0');
    de_set_pedal(&r.core, true);
    feed(&r, &b, 1);
    CHECK(r.reply_len == 1 && r.reply[0] == '1');
    b = 'H';
    feed(&r, &b, 1);
    CHECK(de_get_outputs(&r.core).monopolar && !de_get_outputs(&r.core).bipolar);
    CHECK(r.reply_len == 0);
    /* The seed's protocol has no refresh: it stays on. */
    run_to(&r, r.now_ms + 5000);
    CHECK(de_get_outputs(&r.core).monopolar);
    b = '\n';
    feed(&r, &b, 1);
    CHECK(de_get_outputs(&r.core).monopolar);
    b = 'L';
    feed(&r, &b, 1);
    CHECK(is_off(&r));
    /* Any other byte switches off. */
    b = 'H';
    feed(&r, &b, 1);
    b = 'x';
    feed(&r, &b, 1);
    CHECK(is_off(&r));
}

static void test_legacy_ends_with_first_safe_frame(void) {
    rig r;
    uint8_t b = 'H';
    start(&r, true);
    send(&r, DE_CMD_HELLO, NULL, 0);
    feed(&r, &b, 1);
    CHECK(is_off(&r) && r.core.fault == DE_FAULT_STRAY_BYTE);
    /* A bad-checksum frame does not end legacy mode. */
    start(&r, true);
    {
        uint8_t frame[DE_MAX_FRAME];
        size_t n = de_encode(0, DE_CMD_HELLO, NULL, 0, frame, sizeof frame);
        frame[n - 1] ^= 0xFFu;
        feed(&r, frame, n);
    }
    CHECK(!r.core.safe_mode);
    feed(&r, &b, 1);
    CHECK(de_get_outputs(&r.core).monopolar);
}

static void test_legacy_disabled(void) {
    rig r;
    uint8_t b = 'H';
    start(&r, false);
    feed(&r, &b, 1);
    CHECK(is_off(&r) && r.core.fault == DE_FAULT_POWER_UP);
    b = 'R';
    feed(&r, &b, 1);
    CHECK(r.reply_len == 0);
}

static void test_short_reply_buffer_gets_nothing(void) {
    rig r;
    uint8_t frame[DE_MAX_FRAME];
    uint8_t small[4];
    size_t n, i, got = 0;
    start(&r, true);
    n = de_encode(0, DE_CMD_HELLO, NULL, 0, frame, sizeof frame);
    for (i = 0; i < n; i++) {
        got += de_receive(&r.core, frame[i], r.now_ms, small, sizeof small);
    }
    CHECK(got == 0);
    CHECK(r.core.fault == DE_FAULT_NONE);
}

static void test_clock_wraps(void) {
    rig r;
    start(&r, true);
    r.now_ms = 0xFFFFFFF0u;
    de_init(&r.core, true, r.now_ms);
    send(&r, DE_CMD_HELLO, NULL, 0);
    send(&r, DE_CMD_MONOPOLAR_ON, NULL, 0);
    run_to(&r, 0xFFFFFFFFu);
    r.now_ms = 50; /* 66 ms after switching on, across the wrap */
    de_tick(&r.core, r.now_ms);
    CHECK(de_get_outputs(&r.core).monopolar);
    r.now_ms = 90;
    de_tick(&r.core, r.now_ms);
    CHECK(is_off(&r) && r.core.fault == DE_FAULT_WATCHDOG);
}

int main(void) {
    test_crc_check_value();
    test_encode_layout();
    test_power_up_is_off_and_refuses_on_until_hello();
    test_status_reply_echoes_seq_and_reports_pedal();
    test_refresh_keeps_energy_on();
    test_status_queries_do_not_refresh();
    test_watchdog_expiry_switches_off_and_latches();
    test_late_refresh_without_tick_does_not_revive();
    test_watchdog_is_configurable();
    test_watchdog_out_of_range_is_a_fault();
    test_bad_checksum_switches_off();
    test_bad_length_switches_off();
    test_unknown_command_switches_off();
    test_out_of_order_sequence_switches_off();
    test_sequence_wraps();
    test_truncated_frame_switches_off();
    test_stray_byte_in_safe_mode_switches_off();
    test_first_fault_is_kept();
    test_both_modes_switches_everything_off();
    test_off_always_works();
    test_legacy_protocol();
    test_legacy_ends_with_first_safe_frame();
    test_legacy_disabled();
    test_short_reply_buffer_gets_nothing();
    test_clock_wraps();
    printf("firmware core: %d checks, %d failed\n", checks, failures);
    return failures == 0 ? 0 : 1;
}
