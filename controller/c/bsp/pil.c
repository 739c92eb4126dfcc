/* Processor-in-the-loop main: the rig drives cfw (the controller core) over the SLCAN link, tick by tick.
 *
 * Lockstep: the host sends the parameters (PIL_ID_PARAMS, PIL_ID_INIT), then for each controller tick the
 * frames the controller received, each after its arrival time (PIL_ID_RXTIME), and the tick time (PIL_ID_TICK);
 * the target runs cfw_tick once and answers with the frames to send, the tick's telemetry and the end-of-tick
 * marker carrying the SysTick counts cfw_tick took. The target's own clock decides nothing. */
#include <math.h>
#include <stddef.h>
#include <string.h>

#include "../cfw.h"
#include "bsp.h"
#include "pil.h"
#include "slcan.h"

#define RX_MAX 16u
#define SINGLE (sizeof(fw_real) == sizeof(float)) /* as cfw.c: sinf / cosf in single precision */

typedef struct {
    fw_real phi_meas, phi_dot_hat, u_cmd, x_meas, x_dot_hat;
    uint32_t state, frames_rejected;
} pil_tick_tm_t;

static union {
    cfw_params_t p;
    uint8_t bytes[sizeof(cfw_params_t)];
} params;
static cfw_frame_t rx[RX_MAX];
static uint32_t n_rx, ticks;
static double rx_time;
static int have_rx_time, ready, echo;
/* real time: armed by PIL_ID_START, running from the first frame on */
static int rt_armed, rt_running;
static uint32_t rt_period, rt_phase, rt_seen, rt_ticks, rt_lost;
static uint64_t rt_origin; /* timer counts of tick 0 */
static int64_t rt_k;

static uint32_t get_u32(const uint8_t *d) {
    return (uint32_t)d[0] | (uint32_t)d[1] << 8 | (uint32_t)d[2] << 16 | (uint32_t)d[3] << 24;
}

static void put_u32(uint8_t *d, uint32_t v) {
    for (uint32_t i = 0; i < 4u; ++i) d[i] = (uint8_t)(v >> (8u * i));
}

static double get_double(const uint8_t *d) {
    double v;
    memcpy(&v, d, sizeof v);
    return v;
}

static void send_pair(uint32_t id, uint32_t a, uint32_t b) {
    uint8_t d[8];
    put_u32(d, a);
    put_u32(d + 4, b);
    slcan_send(id, 1, d, 8u);
}

/* a block of bytes as frames of 8 on id, id + 1, ... (the last one shorter) */
static void send_block(uint32_t id, const void *block, uint32_t n) {
    const uint8_t *b = block;
    for (uint32_t off = 0; off < n; off += 8u, ++id) slcan_send(id, 1, b + off, n - off < 8u ? n - off : 8u);
}

static void error(uint32_t code, uint32_t detail) { send_pair(PIL_ID_ERROR, code, detail); }

static void tick(double now) {
    cfw_frame_t tx[CFW_MAX_TX];
    if (!ready) {
        error(PIL_ERR_NOT_READY, 0u);
        return;
    }
    uint32_t t0 = bsp_systick();
    uint32_t n_tx = cfw_tick(now, rx, n_rx, tx, CFW_MAX_TX);
    uint32_t t1 = bsp_systick();
    n_rx = 0u;
    for (uint32_t i = 0; i < n_tx; ++i) slcan_send(tx[i].can_id, tx[i].can_id > 0x7FFu, tx[i].data, tx[i].len);
    const cfw_telemetry_t *tm = cfw_telemetry();
    pil_tick_tm_t out = {tm->phi_meas, tm->phi_dot_hat, tm->u_cmd, tm->x_meas, tm->x_dot_hat, tm->state,
                         tm->frames_rejected};
    send_block(PIL_ID_TICK_TM, &out, (uint32_t)offsetof(pil_tick_tm_t, frames_rejected) + 4u);
    send_pair(PIL_ID_END, (t0 - t1) & 0x00FFFFFFu, ++ticks);
}

static double time_s(uint64_t counts) { return (double)counts / (double)BSP_TIMER_HZ; }

/* A real-time tick, woken by SysTick: its number from timer 0 (SysTick interrupts that merged while QEMU was not
 * scheduled are counted as lost), cfw_tick at the tick's nominal time, its frames out. */
static void rt_tick(void) {
    cfw_frame_t tx[CFW_MAX_TX];
    uint64_t now = bsp_time_counts();
    if (now + rt_period / 2u < rt_origin) return; /* not tick 0 yet */
    int64_t k = (int64_t)((now - rt_origin + rt_period / 2u) / rt_period);
    if (rt_k >= 0 && k > rt_k + 1) rt_lost += (uint32_t)(k - rt_k - 1);
    if (k <= rt_k) return; /* a late wake-up of a tick already run */
    rt_k = k;
    ++rt_ticks;
    uint32_t n_tx = cfw_tick(time_s(rt_origin + (uint64_t)k * rt_period), rx, n_rx, tx, CFW_MAX_TX);
    n_rx = 0u;
    for (uint32_t i = 0; i < n_tx; ++i) slcan_send(tx[i].can_id, tx[i].can_id > 0x7FFu, tx[i].data, tx[i].len);
}

static void dump(void) {
    for (uint32_t i = 0; ready && i < n_rx; ++i) cfw_receive(rx[i].can_id, rx[i].data, rx[i].len, rx[i].t);
    n_rx = 0u;
    send_block(PIL_ID_DUMP_TM, cfw_telemetry(), (uint32_t)sizeof(cfw_telemetry_t));
    send_pair(PIL_ID_STACK, bsp_stack_used(), bsp_rx_overruns());
}

static void reserved(uint32_t id, const uint8_t *data, uint32_t len) {
    if (id >= PIL_ID_PARAMS && id < PIL_ID_PARAMS + 0x400u) {
        uint32_t off = 8u * (id - PIL_ID_PARAMS);
        if (off + len > sizeof params.bytes) error(PIL_ERR_PARAMS_RANGE, off);
        else memcpy(params.bytes + off, data, len);
        return;
    }
    uint32_t need = (id == PIL_ID_INFO || id == PIL_ID_DUMP || id == PIL_ID_STOP) ? 0u : id == PIL_ID_INIT ? 4u
                  : id == PIL_ID_FAULT_TEST ? 6u : id == PIL_ID_ECHO ? 1u : 8u;
    if (len != need) {
        error(PIL_ERR_BAD_LENGTH, id);
        return;
    }
    switch (id) {
    case PIL_ID_INFO: {
        uint8_t d[8] = {(uint8_t)CFW_ABI_VERSION, (uint8_t)sizeof(fw_real)};
        d[2] = (uint8_t)sizeof(cfw_params_t), d[3] = (uint8_t)(sizeof(cfw_params_t) >> 8);
        d[4] = (uint8_t)sizeof(cfw_telemetry_t), d[5] = (uint8_t)(sizeof(cfw_telemetry_t) >> 8);
        d[6] = (uint8_t)bsp_stack_size(), d[7] = (uint8_t)(bsp_stack_size() >> 8);
        slcan_send(PIL_ID_INFO_REPLY, 1, d, 8u);
        break;
    }
    case PIL_ID_INIT: {
        int rc = get_u32(data) == sizeof(cfw_params_t) ? cfw_init(&params.p) : PIL_ERR_LENGTH;
        ready = rc == CFW_OK;
        n_rx = 0u, ticks = 0u, have_rx_time = 0;
        send_pair(PIL_ID_INIT_REPLY, (uint32_t)rc, (uint32_t)sizeof(cfw_params_t));
        break;
    }
    case PIL_ID_RXTIME:
        rx_time = get_double(data);
        have_rx_time = 1;
        break;
    case PIL_ID_TICK:
        tick(get_double(data));
        break;
    case PIL_ID_DUMP:
        dump();
        break;
    case PIL_ID_START:
        rt_period = get_u32(data), rt_phase = get_u32(data + 4);
        if (!ready || rt_period == 0u || rt_period > 0x01000000u || rt_phase == 0u || rt_phase > rt_period) {
            error(ready ? PIL_ERR_BAD_LENGTH : PIL_ERR_NOT_READY, id);
            break;
        }
        rt_armed = 1, rt_running = 0, rt_ticks = rt_lost = 0u, rt_k = -1, n_rx = 0u;
        break;
    case PIL_ID_STOP:
        bsp_systick_stop();
        send_pair(PIL_ID_STOPPED, rt_ticks, rt_lost);
        rt_armed = rt_running = 0;
        break;
    case PIL_ID_ECHO:
        echo = data[0] != 0u;
        break;
    case PIL_ID_MATH: { /* the C library's sin and cos as the core calls them (sinf / cosf in single precision) */
        fw_real x = (fw_real)get_double(data);
        fw_real v[2] = {SINGLE ? (fw_real)sinf((float)x) : (fw_real)sin((double)x),
                        SINGLE ? (fw_real)cosf((float)x) : (fw_real)cos((double)x)};
        slcan_send(PIL_ID_MATH_SIN, 1, (const uint8_t *)&v[0], (uint32_t)sizeof(fw_real));
        slcan_send(PIL_ID_MATH_COS, 1, (const uint8_t *)&v[1], (uint32_t)sizeof(fw_real));
        break;
    }
    case PIL_ID_FAULT_TEST:
        if (memcmp(data, "FAULT!", 6) == 0) (void)*(volatile uint32_t *)0xF0000000u; /* no memory there */
        break;
    default:
        error(PIL_ERR_BAD_LENGTH, id);
        break;
    }
}

static void on_frame(uint32_t id, int extended, const uint8_t *data, uint32_t len) {
    if (extended && id >= PIL_ID_PARAMS) {
        reserved(id, data, len);
        return;
    }
    if (echo) {
        slcan_send(id, extended, data, len);
        return;
    }
    if (rt_armed) { /* real time: the frame's time is its arrival on the target's own clock */
        uint64_t now = bsp_time_counts();
        if (!rt_running) {
            rt_running = 1;
            rt_origin = now + rt_phase;
            rt_seen = 0u;
            bsp_systick_start(rt_phase, rt_period);
        }
        rx_time = time_s(now);
        have_rx_time = 1;
    }
    if (!have_rx_time) {
        error(PIL_ERR_NO_RXTIME, id);
        return;
    }
    if (n_rx == RX_MAX) {
        error(PIL_ERR_RX_FULL, id);
        return;
    }
    cfw_frame_t *f = &rx[n_rx++];
    f->t = rx_time;
    f->can_id = id;
    f->len = (uint8_t)len;
    memcpy(f->data, data, len);
    have_rx_time = 0;
}

int main(void) {
    slcan_init(on_frame);
    for (;;) {
        int b;
        while ((b = bsp_uart_getc()) >= 0) slcan_feed((uint8_t)b);
        if (rt_running && bsp_systick_ticks() != rt_seen) {
            rt_seen = bsp_systick_ticks();
            rt_tick();
        }
        bsp_idle(rt_running ? rt_seen : bsp_systick_ticks());
    }
}
