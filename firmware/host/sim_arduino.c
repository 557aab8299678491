/*
 * A simulated Arduino: the firmware's protocol core on a pseudo-terminal, so the host driver can
 * be tested against the same code the board runs.
 *
 *   sim_arduino [--pedal] [--no-legacy] [--boot-ms N] [--manual-clock]
 *
 * Opens a pty, prints the path of its serial end (the "device") on stdout, then serves the core
 * on it until stdin closes or it is killed. The pedal reads pressed with --pedal. With --boot-ms,
 * bytes are dropped for the first N ms, as an Arduino's boot loader does after the port opens.
 * With --manual-clock, time stands still except when a line "advance N" on stdin moves it N ms
 * on; each such line is answered by "now T" on stdout once the core has ticked, so tests of the
 * watchdog do not depend on how busy the machine is. Output changes are logged on stderr.
 */
#define _XOPEN_SOURCE 600

#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "de_protocol.h"

static bool manual_clock = false;
static uint32_t manual_now_ms = 1000;

static uint32_t now_ms(void) {
    struct timespec ts;
    if (manual_clock) {
        return manual_now_ms;
    }
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint32_t)((uint64_t)ts.tv_sec * 1000u + (uint64_t)ts.tv_nsec / 1000000u);
}

/* Raw 8-bit line, no echo: what an Arduino's USB serial looks like. */
static int make_raw(int fd) {
    struct termios t;
    if (tcgetattr(fd, &t) != 0) {
        return -1;
    }
    t.c_iflag &= ~(tcflag_t)(IGNBRK | BRKINT | PARMRK | ISTRIP | INLCR | IGNCR | ICRNL | IXON);
    t.c_oflag &= ~(tcflag_t)OPOST;
    t.c_lflag &= ~(tcflag_t)(ECHO | ECHONL | ICANON | ISIG | IEXTEN);
    t.c_cflag &= ~(tcflag_t)(CSIZE | PARENB);
    t.c_cflag |= CS8;
    t.c_cc[VMIN] = 1;
    t.c_cc[VTIME] = 0;
    return tcsetattr(fd, TCSANOW, &t);
}

static int write_all(int fd, const uint8_t *p, size_t n) {
    while (n > 0) {
        ssize_t w = write(fd, p, n);
        if (w < 0) {
            if (errno == EINTR || errno == EAGAIN) {
                continue;
            }
            return -1;
        }
        p += w;
        n -= (size_t)w;
    }
    return 0;
}

int main(int argc, char **argv) {
    bool pedal = false;
    bool legacy = true;
    long boot_ms = 0;
    uint32_t started;
    int i, master, slave;
    char *slave_name;
    de_core core;
    de_outputs shown = {false, false};
    char line[64];
    size_t line_len = 0;

    for (i = 1; i < argc; i++) {
        if (strcmp(argv[i], "--pedal") == 0) {
            pedal = true;
        } else if (strcmp(argv[i], "--no-legacy") == 0) {
            legacy = false;
        } else if (strcmp(argv[i], "--manual-clock") == 0) {
            manual_clock = true;
        } else if (strcmp(argv[i], "--boot-ms") == 0 && i + 1 < argc) {
            char *end;
            boot_ms = strtol(argv[++i], &end, 10);
            if (*end != '\0' || boot_ms < 0 || boot_ms > 60000) {
                fprintf(stderr, "sim_arduino: --boot-ms %s: expected 0..=60000 milliseconds\n", argv[i]);
                return 2;
            }
        } else {
            fprintf(stderr, "sim_arduino: unknown option %s (expected --pedal, --no-legacy, --boot-ms N or --manual-clock)\n",
                    argv[i]);
            return 2;
        }
    }
    master = posix_openpt(O_RDWR | O_NOCTTY);
    if (master < 0 || grantpt(master) != 0 || unlockpt(master) != 0 || (slave_name = ptsname(master)) == NULL) {
        perror("sim_arduino: pty");
        return 1;
    }
    /* Held open so the master never sees a hang-up while the driver reopens its end. */
    slave = open(slave_name, O_RDWR | O_NOCTTY);
    if (slave < 0 || make_raw(slave) != 0) {
        perror("sim_arduino: pty serial end");
        return 1;
    }
    started = now_ms();
    de_init(&core, legacy, started);
    de_set_pedal(&core, pedal);
    printf("%s\n", slave_name);
    fflush(stdout);

    for (;;) {
        struct pollfd fds[2];
        uint8_t in[64];
        fds[0].fd = master;
        fds[0].events = POLLIN;
        fds[1].fd = STDIN_FILENO;
        fds[1].events = POLLIN;
        if (poll(fds, 2, 1) < 0 && errno != EINTR) {
            perror("sim_arduino: poll");
            return 1;
        }
        if (fds[1].revents & (POLLIN | POLLHUP | POLLERR)) {
            ssize_t n = read(STDIN_FILENO, in, sizeof in);
            ssize_t k;
            if (n <= 0) {
                return 0; /* whoever started us is gone */
            }
            for (k = 0; k < n && manual_clock; k++) {
                if (in[k] != '\n' && line_len < sizeof line - 1) {
                    line[line_len++] = (char)in[k];
                } else if (in[k] == '\n') {
                    unsigned long step;
                    line[line_len] = '\0';
                    line_len = 0;
                    if (sscanf(line, "advance %lu", &step) != 1) {
                        fprintf(stderr, "sim_arduino: bad clock line \"%s\" (expected \"advance N\")\n", line);
                        return 2;
                    }
                    manual_now_ms += (uint32_t)step;
                    de_tick(&core, manual_now_ms);
                    printf("now %lu\n", (unsigned long)manual_now_ms);
                    fflush(stdout);
                }
            }
        }
        if (fds[0].revents & POLLIN) {
            ssize_t n = read(master, in, sizeof in);
            ssize_t k;
            if (n < 0 && errno != EINTR && errno != EAGAIN) {
                perror("sim_arduino: read");
                return 1;
            }
            if ((uint32_t)(now_ms() - started) < (uint32_t)boot_ms) {
                continue; /* the boot loader eats them */
            }
            for (k = 0; k < n; k++) {
                uint8_t reply[DE_REPLY_MAX];
                size_t r = de_receive(&core, in[k], now_ms(), reply, sizeof reply);
                if (r > 0 && write_all(master, reply, r) != 0) {
                    perror("sim_arduino: write");
                    return 1;
                }
            }
        }
        de_tick(&core, now_ms());
        {
            de_outputs o = de_get_outputs(&core);
            if (o.monopolar != shown.monopolar || o.bipolar != shown.bipolar) {
                fprintf(stderr, "sim_arduino: monopolar=%d bipolar=%d fault=%d\n", o.monopolar, o.bipolar,
                        (int)core.fault);
                shown = o;
            }
        }
    }
}
