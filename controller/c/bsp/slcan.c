/* SLCAN (Lawicel ASCII) responder; see slcan.h. */
#include "slcan.h"

#include "bsp.h"

static char line[SLCAN_MAX_LINE];
static uint32_t line_len;
static int line_overflow, channel_open;
static slcan_frame_fn frame_handler;

static const char HEX[] = "0123456789ABCDEF";

static int hex_value(char c) {
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    return -1;
}

/* n hex digits at s into *out; 0 if one is not a hex digit */
static int parse_hex(const char *s, uint32_t n, uint32_t *out) {
    uint32_t v = 0;
    for (uint32_t i = 0; i < n; ++i) {
        int d = hex_value(s[i]);
        if (d < 0) return 0;
        v = (v << 4) | (uint32_t)d;
    }
    *out = v;
    return 1;
}

static void reply(const char *s, uint32_t n) { bsp_uart_write(s, n); }
static void ok(void) { reply("\r", 1); }
static void bell(void) { reply("\a", 1); }

/* t iii l dd.. or T iiiiiiii l dd..: exactly 2 l data digits, nothing after */
static void frame_command(int extended) {
    uint32_t id_digits = extended ? 8u : 3u, id, dlc, byte;
    uint8_t data[8];
    if (!channel_open || line_len < 2u + id_digits || !parse_hex(line + 1, id_digits, &id)
        || !parse_hex(line + 1 + id_digits, 1, &dlc) || dlc > 8u || line_len != 2u + id_digits + 2u * dlc
        || id > (extended ? 0x1FFFFFFFu : 0x7FFu)) {
        bell();
        return;
    }
    for (uint32_t i = 0; i < dlc; ++i) {
        if (!parse_hex(line + 2 + id_digits + 2u * i, 2, &byte)) {
            bell();
            return;
        }
        data[i] = (uint8_t)byte;
    }
    reply(extended ? "Z\r" : "z\r", 2);
    if (frame_handler) frame_handler(id, extended, data, dlc);
}

static void command(void) {
    if (line_len == 0u) { /* python-can sends an empty line after S8 (no data bit rate) */
        ok();
        return;
    }
    switch (line[0]) {
    case 'O':
    case 'L':
        channel_open = 1;
        ok();
        break;
    case 'C':
        channel_open = 0;
        ok();
        break;
    case 'S':
        if (line_len == 2u && line[1] >= '0' && line[1] <= '9') ok();
        else bell();
        break;
    case 's':
    case 'Z':
        ok();
        break;
    case 'V':
        reply("V1013\r", 6);
        break;
    case 'N':
        reply("NQM4F\r", 6);
        break;
    case 'F': {
        char f[4] = {'F', '0', bsp_rx_overruns() ? '8' : '0', '\r'}; /* bit 3: data overrun */
        reply(f, 4);
        break;
    }
    case 't':
        frame_command(0);
        break;
    case 'T':
        frame_command(1);
        break;
    default: /* remote and FD frames, and anything else: not supported */
        bell();
        break;
    }
}

void slcan_init(slcan_frame_fn on_frame) {
    frame_handler = on_frame;
    line_len = 0u;
    line_overflow = channel_open = 0;
}

void slcan_feed(uint8_t byte) {
    if (byte == '\r') {
        if (line_overflow) bell();
        else command();
        line_len = 0u;
        line_overflow = 0;
    } else if (byte == '\n') {
        /* some hosts end lines with CR LF */
    } else if (line_len < SLCAN_MAX_LINE) {
        line[line_len++] = (char)byte;
    } else {
        line_overflow = 1;
    }
}

void slcan_send(uint32_t id, int extended, const uint8_t *data, uint32_t len) {
    char out[2u + 8u + 1u + 16u + 1u];
    uint32_t n = 0, digits = extended ? 8u : 3u;
    out[n++] = extended ? 'T' : 't';
    for (uint32_t i = 0; i < digits; ++i) out[n++] = HEX[(id >> (4u * (digits - 1u - i))) & 0xFu];
    out[n++] = (char)('0' + len);
    for (uint32_t i = 0; i < len; ++i) {
        out[n++] = HEX[data[i] >> 4];
        out[n++] = HEX[data[i] & 0xFu];
    }
    out[n++] = '\r';
    bsp_uart_write(out, n);
}

int slcan_is_open(void) { return channel_open; }
