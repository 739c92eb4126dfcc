/* cartpole-hil controller firmware core (see cfw.h and docs/firmware.md).
 *
 * Every floating-point expression is written in the operation order of the Python firmware
 * (controller/firmware.py, observers.py, laws.py, fuzzy.py, bus/codec.py), so that with FW_FLOAT = double and
 * no floating-point contraction (-ffp-contract=off, no -ffast-math) the two produce the same bits.
 */
#include "cfw.h"

#include <math.h>
#include <stddef.h>

#define FW_IS_float 1
#define FW_CAT2(a, b) a##b
#define FW_CAT(a, b) FW_CAT2(a, b)
#if FW_CAT(FW_IS_, FW_FLOAT)
#define FW_SINGLE 1
#define R(v) ((fw_real)(v##f))
#define FW_SIN sinf
#define FW_COS cosf
#define FW_ABS fabsf
#define FW_RINT rintf
#define FW_BIG 3.0e38f
#else
#define FW_SINGLE 0
#define R(v) ((fw_real)(v))
#define FW_SIN sin
#define FW_COS cos
#define FW_ABS fabs
#define FW_RINT rint
#define FW_BIG 1e300 /* the Python guard: -1e300 < u < 1e300 */
#endif

typedef struct {
    uint32_t kind; /* CFW_OBS_NONE (backward difference), CFW_OBS_HOICD, CFW_OBS_ESO */
    fw_real m[21];
    fw_real x1, x2, x3, y, b, d;
    uint32_t primed;
} observer_t;

/* E2E_P01CheckStateType (and the CRC start register per received counter) */
typedef struct {
    uint8_t start[16];
    uint8_t nibble_mask, nibble;
    uint8_t last_valid_counter, max_delta_counter, wait_for_first_data, lost_data, status, sync_counter;
    uint8_t no_new_or_repeated_data_counter;
    uint8_t fresh; /* a frame reached the check since the last end of cycle */
} p01_check_t;

/* E2E_P01Protect's state: the next counter, the CRC start register per counter, the data ID nibble */
typedef struct {
    uint8_t start[16];
    uint8_t counter;
    uint64_t nibble;
} p01_tx_t;

/* SecOC's state: the expanded key, CMAC's subkeys, the freshness values */
typedef struct {
    uint8_t rk[176];       /* AES-128 round keys */
    uint8_t k1[16], k2[16]; /* RFC 4493 subkeys */
    uint32_t fv_rx;        /* EncoderAngle: the last FV accepted */
    uint32_t rx_misses;    /* EncoderAngle frames refused since the last one accepted */
    uint32_t rx_pending;   /* out of step: the FV a frame verified at by search, 0 for none */
    uint32_t rx_joined;    /* a frame was accepted since cfw_init or cfw_secoc_set_freshness */
    uint32_t fv_force, fv_status; /* the last FV sent */
    uint32_t len_rx, len_force, len_status; /* secured PDU lengths (CAN FD lengths) */
} secoc_t;

static struct {
    cfw_params_t p;
    cfw_telemetry_t tm;
    observer_t phi_obs, x_obs;
    fw_real period; /* p.period_s in the control arithmetic */
    fw_real r_ts[4], r_ref11[4];
    double t_valid, t_last_tick, t_status;
    uint32_t has_last_tick, has_status;
    uint32_t good_run;
    p01_check_t enc_check;
    p01_tx_t force_tx, status_tx;
    uint8_t crc_table[256];
    secoc_t sec;
    uint32_t ready;
} fw;

/* ---- E2E Profile 1: CRC-8 SAE J1850 polynomial 0x1D, register 0x00, no final xor, over the data ID bytes of
 * the data ID mode, then payload bytes 1..DLC-1 ---- */

static void crc_table_init(void) {
    for (uint32_t byte = 0; byte < 256u; ++byte) {
        uint32_t crc = byte;
        for (int k = 0; k < 8; ++k)
            crc = (crc & 0x80u) ? (((crc << 1) ^ 0x1Du) & 0xFFu) : ((crc << 1) & 0xFFu);
        fw.crc_table[byte] = (uint8_t)crc;
    }
}

/* the register after the data ID bytes of `mode` for a frame carrying `counter` (bus/codec.py
 * p01_start_register) */
static uint8_t p01_start_register(uint16_t data_id, uint32_t mode, uint32_t counter) {
    const uint8_t *table = fw.crc_table;
    uint8_t lo = (uint8_t)(data_id & 0xFFu), hi = (uint8_t)((data_id >> 8) & 0xFFu);
    switch (mode) {
    case CFW_DATAID_BOTH: return table[table[lo] ^ hi];
    case CFW_DATAID_ALT: return counter % 2u == 0u ? table[lo] : table[hi];
    case CFW_DATAID_LOW: return table[lo];
    default: return table[table[lo]]; /* NIBBLE: the low byte, then 0x00 */
    }
}

static uint8_t crc_payload(uint8_t crc, const uint8_t *data, uint32_t len) {
    for (uint32_t i = 1; i < len; ++i) crc = fw.crc_table[crc ^ data[i]];
    return crc;
}

static void p01_check_init(p01_check_t *c, const cfw_message_t *m) {
    for (uint32_t k = 0; k < 16u; ++k) c->start[k] = p01_start_register(m->data_id, m->data_id_mode, k);
    int nibble = m->data_id_mode == CFW_DATAID_NIBBLE;
    c->nibble_mask = nibble ? 0xF0u : 0u;
    c->nibble = nibble ? (uint8_t)(((m->data_id >> 8) & 0x0Fu) << 4) : 0u;
    c->last_valid_counter = 0u;
    c->max_delta_counter = 0u;
    c->wait_for_first_data = 1u;
    c->lost_data = 0u;
    c->status = CFW_E2E_NONEWDATA;
    c->sync_counter = 0u;
    c->no_new_or_repeated_data_counter = 0u;
    c->fresh = 0u;
}

static void p01_tx_init(p01_tx_t *tx, const cfw_message_t *m) {
    for (uint32_t k = 0; k < 16u; ++k) tx->start[k] = p01_start_register(m->data_id, m->data_id_mode, k);
    tx->counter = 0u;
    tx->nibble = m->data_id_mode == CFW_DATAID_NIBBLE ? (uint64_t)((m->data_id >> 8) & 0x0Fu) << 12 : 0u;
}

/* ---- signals ---- */

static int64_t raw_of(uint64_t v, const cfw_signal_t *s) {
    uint64_t mask = (s->bits >= 64u) ? ~(uint64_t)0 : (((uint64_t)1 << s->bits) - 1u);
    uint64_t raw = (v >> s->shift) & mask;
    if (s->is_signed && (raw & ((uint64_t)1 << (s->bits - 1u))))
        return (int64_t)raw - ((int64_t)1 << s->bits);
    return (int64_t)raw;
}

/* raw counts of `value`: round half to even, saturated (and counted) at the signal's range; NaN -> the
 * value of the range nearest zero (bus/codec.py _Tx._quantise) */
static int64_t quantise(const cfw_signal_t *s, fw_real value) {
    fw_real q = (value - s->offset) / s->scale;
    if (q != q) {
        ++fw.tm.tx_saturations;
        int64_t z = 0;
        if (z < s->raw_min) z = s->raw_min;
        if (z > s->raw_max) z = s->raw_max;
        return z;
    }
    fw_real r = FW_RINT(q);
    if (r > (fw_real)s->raw_max) {
        ++fw.tm.tx_saturations;
        return s->raw_max;
    }
    if (r < (fw_real)s->raw_min) {
        ++fw.tm.tx_saturations;
        return s->raw_min;
    }
    return (int64_t)r;
}

static int64_t quantise_count(const cfw_signal_t *s, uint32_t value) {
    if ((int64_t)value > s->raw_max) {
        ++fw.tm.tx_saturations;
        return s->raw_max;
    }
    if ((int64_t)value < s->raw_min) {
        ++fw.tm.tx_saturations;
        return s->raw_min;
    }
    return (int64_t)value;
}

static uint64_t field(const cfw_signal_t *s, int64_t raw) {
    uint64_t mask = (s->bits >= 64u) ? ~(uint64_t)0 : (((uint64_t)1 << s->bits) - 1u);
    return ((uint64_t)raw & mask) << s->shift;
}

/* E2E_P01Protect: the counter (and data ID nibble) into byte 1, the CRC into byte 0; advances the counter
 * 0..14 */
static void finish(cfw_frame_t *f, const cfw_message_t *msg, p01_tx_t *tx, uint64_t body, double t) {
    uint32_t counter = tx->counter;
    body |= ((uint64_t)counter << 8) | tx->nibble;
    tx->counter = (uint8_t)(counter < CFW_P01_MAXCOUNTER ? counter + 1u : 0u);
    f->t = t;
    f->can_id = msg->can_id;
    f->len = msg->dlc;
    for (uint32_t i = 0; i < CFW_MAX_DLC; ++i) f->data[i] = (i < msg->dlc) ? (uint8_t)(body >> (8u * i)) : 0u;
    f->data[0] = crc_payload(tx->start[counter], f->data, msg->dlc);
}

/* ---- AES-128 (FIPS-197) and AES-CMAC (RFC 4493) for SecOC ----
 *
 * Timing: no branch and no loop bound depends on the key or the data. The S-box is a 256-byte table indexed by
 * secret bytes: on a Cortex-M4 (no data cache; flash and SRAM reads take fixed cycles) that is constant time;
 * on a processor with data caches the access pattern can leak through cache timing to code sharing the cache,
 * which the rig's host runs do not defend against (docs/security.md). xtime and the subkey doubling are
 * branch-free; the MAC comparison reads every byte. */

static const uint8_t aes_sbox[256] = {
    0x63, 0x7c, 0x77, 0x7b, 0xf2, 0x6b, 0x6f, 0xc5, 0x30, 0x01, 0x67, 0x2b, 0xfe, 0xd7, 0xab, 0x76,
    0xca, 0x82, 0xc9, 0x7d, 0xfa, 0x59, 0x47, 0xf0, 0xad, 0xd4, 0xa2, 0xaf, 0x9c, 0xa4, 0x72, 0xc0,
    0xb7, 0xfd, 0x93, 0x26, 0x36, 0x3f, 0xf7, 0xcc, 0x34, 0xa5, 0xe5, 0xf1, 0x71, 0xd8, 0x31, 0x15,
    0x04, 0xc7, 0x23, 0xc3, 0x18, 0x96, 0x05, 0x9a, 0x07, 0x12, 0x80, 0xe2, 0xeb, 0x27, 0xb2, 0x75,
    0x09, 0x83, 0x2c, 0x1a, 0x1b, 0x6e, 0x5a, 0xa0, 0x52, 0x3b, 0xd6, 0xb3, 0x29, 0xe3, 0x2f, 0x84,
    0x53, 0xd1, 0x00, 0xed, 0x20, 0xfc, 0xb1, 0x5b, 0x6a, 0xcb, 0xbe, 0x39, 0x4a, 0x4c, 0x58, 0xcf,
    0xd0, 0xef, 0xaa, 0xfb, 0x43, 0x4d, 0x33, 0x85, 0x45, 0xf9, 0x02, 0x7f, 0x50, 0x3c, 0x9f, 0xa8,
    0x51, 0xa3, 0x40, 0x8f, 0x92, 0x9d, 0x38, 0xf5, 0xbc, 0xb6, 0xda, 0x21, 0x10, 0xff, 0xf3, 0xd2,
    0xcd, 0x0c, 0x13, 0xec, 0x5f, 0x97, 0x44, 0x17, 0xc4, 0xa7, 0x7e, 0x3d, 0x64, 0x5d, 0x19, 0x73,
    0x60, 0x81, 0x4f, 0xdc, 0x22, 0x2a, 0x90, 0x88, 0x46, 0xee, 0xb8, 0x14, 0xde, 0x5e, 0x0b, 0xdb,
    0xe0, 0x32, 0x3a, 0x0a, 0x49, 0x06, 0x24, 0x5c, 0xc2, 0xd3, 0xac, 0x62, 0x91, 0x95, 0xe4, 0x79,
    0xe7, 0xc8, 0x37, 0x6d, 0x8d, 0xd5, 0x4e, 0xa9, 0x6c, 0x56, 0xf4, 0xea, 0x65, 0x7a, 0xae, 0x08,
    0xba, 0x78, 0x25, 0x2e, 0x1c, 0xa6, 0xb4, 0xc6, 0xe8, 0xdd, 0x74, 0x1f, 0x4b, 0xbd, 0x8b, 0x8a,
    0x70, 0x3e, 0xb5, 0x66, 0x48, 0x03, 0xf6, 0x0e, 0x61, 0x35, 0x57, 0xb9, 0x86, 0xc1, 0x1d, 0x9e,
    0xe1, 0xf8, 0x98, 0x11, 0x69, 0xd9, 0x8e, 0x94, 0x9b, 0x1e, 0x87, 0xe9, 0xce, 0x55, 0x28, 0xdf,
    0x8c, 0xa1, 0x89, 0x0d, 0xbf, 0xe6, 0x42, 0x68, 0x41, 0x99, 0x2d, 0x0f, 0xb0, 0x54, 0xbb, 0x16,
};

static uint8_t xtime(uint8_t x) { return (uint8_t)((x << 1) ^ (0x1Bu & (0u - (uint32_t)(x >> 7)))); }

static void aes128_expand(const uint8_t key[16], uint8_t rk[176]) {
    static const uint8_t rcon[10] = {0x01, 0x02, 0x04, 0x08, 0x10, 0x20, 0x40, 0x80, 0x1B, 0x36};
    for (uint32_t i = 0; i < 16u; ++i) rk[i] = key[i];
    for (uint32_t i = 16; i < 176u; i += 4u) {
        uint8_t t0 = rk[i - 4u], t1 = rk[i - 3u], t2 = rk[i - 2u], t3 = rk[i - 1u];
        if (i % 16u == 0u) { /* RotWord, SubWord, Rcon */
            uint8_t r = t0;
            t0 = (uint8_t)(aes_sbox[t1] ^ rcon[i / 16u - 1u]);
            t1 = aes_sbox[t2];
            t2 = aes_sbox[t3];
            t3 = aes_sbox[r];
        }
        rk[i] = (uint8_t)(rk[i - 16u] ^ t0);
        rk[i + 1u] = (uint8_t)(rk[i - 15u] ^ t1);
        rk[i + 2u] = (uint8_t)(rk[i - 14u] ^ t2);
        rk[i + 3u] = (uint8_t)(rk[i - 13u] ^ t3);
    }
}

/* one block; the state is column-major, s[4 c + r], as the input bytes */
static void aes128_block(const uint8_t rk[176], const uint8_t in[16], uint8_t out[16]) {
    uint8_t s[16], t[16];
    for (uint32_t i = 0; i < 16u; ++i) s[i] = (uint8_t)(in[i] ^ rk[i]);
    for (uint32_t round = 1; round <= 10u; ++round) {
        for (uint32_t c = 0; c < 4u; ++c) /* SubBytes and ShiftRows: row r moves left by r */
            for (uint32_t r = 0; r < 4u; ++r) t[4u * c + r] = aes_sbox[s[4u * ((c + r) % 4u) + r]];
        for (uint32_t c = 0; c < 4u; ++c) {
            uint8_t *a = &t[4u * c];
            if (round < 10u) { /* MixColumns */
                uint8_t a0 = a[0], a1 = a[1], a2 = a[2], a3 = a[3], all = (uint8_t)(a0 ^ a1 ^ a2 ^ a3);
                a[0] = (uint8_t)(a0 ^ all ^ xtime((uint8_t)(a0 ^ a1)));
                a[1] = (uint8_t)(a1 ^ all ^ xtime((uint8_t)(a1 ^ a2)));
                a[2] = (uint8_t)(a2 ^ all ^ xtime((uint8_t)(a2 ^ a3)));
                a[3] = (uint8_t)(a3 ^ all ^ xtime((uint8_t)(a3 ^ a0)));
            }
            for (uint32_t r = 0; r < 4u; ++r) s[4u * c + r] = (uint8_t)(a[r] ^ rk[16u * round + 4u * c + r]);
        }
    }
    for (uint32_t i = 0; i < 16u; ++i) out[i] = s[i];
}

static void cmac_double(const uint8_t in[16], uint8_t out[16]) {
    uint8_t carry = (uint8_t)(in[0] >> 7);
    for (uint32_t i = 0; i < 15u; ++i) out[i] = (uint8_t)((in[i] << 1) | (in[i + 1u] >> 7));
    out[15] = (uint8_t)((in[15] << 1) ^ (0x87u & (0u - (uint32_t)carry)));
}

static void cmac_subkeys(const uint8_t rk[176], uint8_t k1[16], uint8_t k2[16]) {
    uint8_t zero[16] = {0}, l[16];
    aes128_block(rk, zero, l);
    cmac_double(l, k1);
    cmac_double(k1, k2);
}

/* RFC 4493 section 2.4: CBC-MAC over the blocks, the last one XORed with K1 (complete) or padded 10* and XORed
 * with K2 */
static void cmac(const uint8_t rk[176], const uint8_t k1[16], const uint8_t k2[16], const uint8_t *msg,
                 uint32_t len, uint8_t mac[16]) {
    uint32_t n = len == 0u ? 1u : (len + 15u) / 16u;
    int complete = len != 0u && len % 16u == 0u;
    uint8_t x[16] = {0}, y[16];
    for (uint32_t b = 0; b < n; ++b) {
        for (uint32_t i = 0; i < 16u; ++i) {
            uint32_t k = 16u * b + i;
            uint8_t m = k < len ? msg[k] : (k == len ? 0x80u : 0u);
            if (b == n - 1u) m = (uint8_t)(m ^ (complete ? k1[i] : k2[i]));
            y[i] = (uint8_t)(x[i] ^ m);
        }
        aes128_block(rk, y, x);
    }
    for (uint32_t i = 0; i < 16u; ++i) mac[i] = x[i];
}

void cfw_aes128_encrypt(const uint8_t key[16], const uint8_t in[16], uint8_t out[16]) {
    uint8_t rk[176];
    aes128_expand(key, rk);
    aes128_block(rk, in, out);
}

void cfw_aes_cmac(const uint8_t key[16], const uint8_t *msg, uint32_t len, uint8_t mac[16]) {
    uint8_t rk[176], k1[16], k2[16];
    aes128_expand(key, rk);
    cmac_subkeys(rk, k1, k2);
    cmac(rk, k1, k2, msg, len, mac);
}

/* ---- SecOC (bus/secoc.py): secured PDU = authentic | FV & 0xFF | MAC[0..2] | zeros to the CAN FD length ---- */

static uint32_t fd_length(uint32_t n) {
    static const uint8_t lengths[] = {0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64};
    for (uint32_t i = 0; i < sizeof lengths; ++i)
        if (lengths[i] >= n) return lengths[i];
    return 64u;
}

/* MAC[0..2] of DataID BE16 | pdu[0..n) | FV BE32 */
static void secoc_mac3(uint16_t data_id, const uint8_t *pdu, uint32_t n, uint32_t fv, uint8_t out[3]) {
    uint8_t msg[2u + 8u + 4u], mac[16];
    msg[0] = (uint8_t)(data_id >> 8);
    msg[1] = (uint8_t)data_id;
    for (uint32_t i = 0; i < n; ++i) msg[2u + i] = pdu[i];
    for (uint32_t i = 0; i < 4u; ++i) msg[2u + n + i] = (uint8_t)(fv >> (24u - 8u * i));
    cmac(fw.sec.rk, fw.sec.k1, fw.sec.k2, msg, 2u + n + 4u, mac);
    out[0] = mac[0];
    out[1] = mac[1];
    out[2] = mac[2];
}

static void secoc_protect(cfw_frame_t *f, uint16_t data_id, uint32_t *fv_last, uint32_t secured_len) {
    uint32_t n = f->len, fv = *fv_last + 1u;
    *fv_last = fv;
    f->data[n] = (uint8_t)fv;
    secoc_mac3(data_id, f->data, n, fv, &f->data[n + 1u]);
    for (uint32_t i = n + 4u; i < CFW_MAX_DLC; ++i) f->data[i] = 0u;
    f->len = (uint8_t)secured_len;
}

/* Out of step with the sender (nothing accepted since cfw_init or a resumed FV, or secoc_window frames refused
 * in a row), the receiver tries SECOC_SYNC_SPAN candidate FVs 256 apart and accepts a frame when a second one
 * verifies within the window above the first (bus/secoc.py, SYNC_SPAN). */
#define SECOC_SYNC_SPAN 64u

static int secoc_mac_ok(const uint8_t *data, uint32_t n, uint64_t fv) {
    uint8_t mac[3];
    secoc_mac3(fw.p.secoc_data_id[0], data, n, (uint32_t)fv, mac);
    uint8_t diff = (uint8_t)((mac[0] ^ data[n + 1u]) | (mac[1] ^ data[n + 2u]) | (mac[2] ^ data[n + 3u]));
    return diff == 0u;
}

static uint32_t secoc_accept(uint64_t fv) {
    fw.sec.fv_rx = (uint32_t)fv;
    fw.sec.rx_misses = 0u;
    fw.sec.rx_pending = 0u;
    fw.sec.rx_joined = 1u;
    return CFW_SECOC_OK;
}

static uint32_t secoc_refuse(uint32_t status) {
    if (fw.sec.rx_misses < 0xFFFFFFFFu) ++fw.sec.rx_misses;
    return status;
}

/* CFW_SECOC_OK (the authentic PDU is data[0..dlc)), _MAC_FAILED or _FRESHNESS_FAILED */
static uint32_t secoc_verify(const uint8_t *data, uint32_t len) {
    uint32_t n = fw.p.encoder.dlc;
    if (data == NULL || len != fw.sec.len_rx) return secoc_refuse(CFW_SECOC_MAC_FAILED);
    uint8_t pad = 0u;
    for (uint32_t i = n + 4u; i < len; ++i) pad = (uint8_t)(pad | data[i]);
    if (pad != 0u) return secoc_refuse(CFW_SECOC_MAC_FAILED);
    uint64_t last = fw.sec.fv_rx, fv = (last & ~(uint64_t)0xFFu) | data[n];
    if (fv <= last) fv += 0x100u;
    uint32_t status;
    if (fv - last <= fw.p.secoc_window && fv <= 0xFFFFFFFFu) {
        if (secoc_mac_ok(data, n, fv)) return secoc_accept(fv);
        status = CFW_SECOC_MAC_FAILED;
    } else {
        status = CFW_SECOC_FRESHNESS_FAILED;
    }
    if (fw.sec.rx_joined && fw.sec.rx_misses < fw.p.secoc_window) return secoc_refuse(status);
    for (uint32_t j = 0u; j < SECOC_SYNC_SPAN; ++j) {
        uint64_t cand = fv + ((uint64_t)j << 8);
        if (cand > 0xFFFFFFFFu) break;
        if (secoc_mac_ok(data, n, cand)) {
            uint64_t pending = fw.sec.rx_pending;
            if (pending != 0u && cand > pending && cand - pending <= fw.p.secoc_window) return secoc_accept(cand);
            fw.sec.rx_pending = (uint32_t)cand;
            return secoc_refuse(CFW_SECOC_FRESHNESS_FAILED);
        }
    }
    return secoc_refuse(status);
}

/* ---- observers (controller/observers.py) ---- */

static void obs_reset(observer_t *o, fw_real y0) {
    o->x1 = y0;
    o->x2 = R(0.0);
    o->x3 = R(0.0);
    o->y = R(0.0);
    o->b = R(0.0);
    o->d = R(0.0);
    o->primed = 0u;
    if (o->kind == CFW_OBS_NONE) o->y = y0;
}

static fw_real obs_update(observer_t *o, fw_real y, fw_real u) {
    const fw_real *m = o->m;
    if (o->kind == CFW_OBS_NONE) {
        if (o->primed) o->d = (y - o->y) / fw.period;
        o->y = y;
        o->primed = 1u;
        return o->d;
    }
    if (o->kind == CFW_OBS_HOICD) {
        if (!o->primed) {
            o->y = y;
            o->primed = 1u;
            return o->x2;
        }
        fw_real x1 = o->x1, x2 = o->x2, x3 = o->x3, y0 = o->y;
        o->x1 = m[0] * x1 + m[1] * x2 + m[2] * x3 + m[9] * y0 + m[12] * y;
        o->x2 = m[3] * x1 + m[4] * x2 + m[5] * x3 + m[10] * y0 + m[13] * y;
        o->x3 = m[6] * x1 + m[7] * x2 + m[8] * x3 + m[11] * y0 + m[14] * y;
        o->y = y;
        return o->x2;
    }
    /* ESO: b = -cos(phi) / (l D), linear in time between samples with u held */
    fw_real c = FW_COS(y);
    fw_real b_new = -c / (fw.p.l * (fw.p.m_p * (R(1.0) - c * c) + fw.p.m_c));
    if (!o->primed) {
        o->y = y;
        o->b = b_new;
        o->primed = 1u;
        return o->x2;
    }
    fw_real x1 = o->x1, x2 = o->x2, x3 = o->x3, y0 = o->y;
    fw_real v0 = o->b * u;
    fw_real v1 = b_new * u;
    o->x1 = m[0] * x1 + m[1] * x2 + m[2] * x3 + m[9] * y0 + m[12] * y + m[15] * v0 + m[18] * v1;
    o->x2 = m[3] * x1 + m[4] * x2 + m[5] * x3 + m[10] * y0 + m[13] * y + m[16] * v0 + m[19] * v1;
    o->x3 = m[6] * x1 + m[7] * x2 + m[8] * x3 + m[11] * y0 + m[14] * y + m[17] * v0 + m[20] * v1;
    o->y = y;
    o->b = b_new;
    return o->x2;
}

/* ---- T-S memberships and the laws (controller/laws.py, fuzzy.py) ---- */

static fw_real clip(fw_real z, fw_real lo, fw_real hi) { return z < lo ? lo : (z > hi ? hi : z); }

static void memberships(const fw_real *lo, const fw_real *hi, const fw_real *r, fw_real phi, fw_real phi_dot,
                        fw_real t[4]) {
    fw_real s = FW_SIN(phi);
    fw_real z1 = R(1.0) / (fw.p.l * (fw.p.m_p * s * s + fw.p.m_c));
    fw_real z2 = (phi > R(1e-9) || phi < R(-1e-9)) ? s / phi : R(1.0);
    fw_real z3 = FW_COS(phi);
    fw_real z4 = phi_dot * s;
    z1 = clip(z1, lo[0], hi[0]);
    z2 = clip(z2, lo[1], hi[1]);
    z3 = clip(z3, lo[2], hi[2]);
    z4 = clip(z4, lo[3], hi[3]);
    t[0] = (z1 - lo[0]) * r[0];
    t[1] = (z2 - lo[1]) * r[1];
    t[2] = (z3 - lo[2]) * r[2];
    t[3] = (z4 - lo[3]) * r[3];
}

static fw_real blend16(const fw_real *c, const fw_real t[4]) {
    fw_real t1 = t[0], t2 = t[1], t3 = t[2], t4 = t[3];
    fw_real a0 = c[0] + t1 * (c[1] - c[0]);
    fw_real a1 = c[2] + t1 * (c[3] - c[2]);
    fw_real a2 = c[4] + t1 * (c[5] - c[4]);
    fw_real a3 = c[6] + t1 * (c[7] - c[6]);
    fw_real a4 = c[8] + t1 * (c[9] - c[8]);
    fw_real a5 = c[10] + t1 * (c[11] - c[10]);
    fw_real a6 = c[12] + t1 * (c[13] - c[12]);
    fw_real a7 = c[14] + t1 * (c[15] - c[14]);
    fw_real b0 = a0 + t2 * (a1 - a0);
    fw_real b1 = a2 + t2 * (a3 - a2);
    fw_real b2 = a4 + t2 * (a5 - a4);
    fw_real b3 = a6 + t2 * (a7 - a6);
    fw_real c0 = b0 + t3 * (b1 - b0);
    fw_real c1 = b2 + t3 * (b3 - b2);
    return c0 + t4 * (c1 - c0);
}

static fw_real law_lqr(fw_real x, fw_real x_dot, fw_real phi, fw_real phi_dot) {
    const fw_real *k = fw.p.lqr_k;
    return -(k[0] * x + k[1] * x_dot + k[2] * phi + k[3] * phi_dot);
}

static fw_real law_ts(fw_real phi, fw_real phi_dot) {
    fw_real t[4];
    memberships(fw.p.ts_lo, fw.p.ts_hi, fw.r_ts, phi, phi_dot, t);
    return -(blend16(fw.p.ts_f[0], t) * phi + blend16(fw.p.ts_f[1], t) * phi_dot);
}

static fw_real law_ref11(fw_real x, fw_real x_dot, fw_real phi, fw_real phi_dot) {
    fw_real t[4];
    memberships(fw.p.ref11_lo, fw.p.ref11_hi, fw.r_ref11, phi, phi_dot, t);
    return -(blend16(fw.p.ref11_f[0], t) * x + blend16(fw.p.ref11_f[1], t) * x_dot
             + blend16(fw.p.ref11_f[2], t) * phi + blend16(fw.p.ref11_f[3], t) * phi_dot);
}

static fw_real law(fw_real x, fw_real x_dot, fw_real phi, fw_real phi_dot) {
    switch (fw.p.law) {
    case CFW_LAW_LQR: return law_lqr(x, x_dot, phi, phi_dot);
    case CFW_LAW_TS: return law_ts(phi, phi_dot);
    case CFW_LAW_INTEGRATED: return law_ts(phi, phi_dot) + law_lqr(x, x_dot, phi, phi_dot);
    default: return law_ref11(x, x_dot, phi, phi_dot);
    }
}

/* ---- init ---- */

static int signal_fits(const cfw_signal_t *s, const cfw_message_t *m) {
    return s->bits >= 1u && s->bits <= 32u && (uint32_t)s->shift + s->bits <= 8u * m->dlc && s->raw_min <= s->raw_max
           && s->scale != R(0.0);
}

/* an authentic PDU is at most 8 bytes (its signals are packed in a 64-bit word) */
static int message_fits(const cfw_message_t *m) { return m->dlc >= 2u && m->dlc <= 8u; }

int cfw_init(const cfw_params_t *params) {
    fw.ready = 0u;
    if (params == NULL) return CFW_ERR_NULL;
    const cfw_params_t *p = params;
    if (p->abi_version != CFW_ABI_VERSION) return CFW_ERR_CHOICE;
    if (p->law > CFW_LAW_REF11 || p->observer > CFW_OBS_ESO || p->x_hoicd > 1u || p->observer_init > 1u
        || p->rearm_frames < 1u || p->max_delta_counter_init > CFW_P01_MAXCOUNTER
        || p->max_no_new_or_repeated_data > CFW_P01_MAXCOUNTER || p->sync_counter_init > CFW_P01_MAXCOUNTER
        || p->encoder.data_id_mode > CFW_DATAID_NIBBLE || p->force.data_id_mode > CFW_DATAID_NIBBLE
        || p->status.data_id_mode > CFW_DATAID_NIBBLE)
        return CFW_ERR_CHOICE;
    if (!(p->period_s > 0.0) || !(p->timeout_s > 0.0) || !(p->status_period_s > 0.0) || !(p->u_max > R(0.0)))
        return CFW_ERR_TIMING;
    if (!message_fits(&p->encoder) || !message_fits(&p->force) || !message_fits(&p->status)
        || !signal_fits(&p->phi, &p->encoder) || !signal_fits(&p->x, &p->encoder)
        || !signal_fits(&p->end_stop, &p->encoder) || !signal_fits(&p->force_n, &p->force)
        || !signal_fits(&p->mode, &p->force) || !signal_fits(&p->st_state, &p->status)
        || !signal_fits(&p->st_crc, &p->status) || !signal_fits(&p->st_counter, &p->status)
        || !signal_fits(&p->st_timeouts, &p->status) || !signal_fits(&p->st_overruns, &p->status)
        || !signal_fits(&p->st_trip, &p->status))
        return CFW_ERR_LAYOUT;
    for (int i = 0; i < 4; ++i)
        if (!(p->ts_lo[i] < p->ts_hi[i]) || !(p->ref11_lo[i] < p->ref11_hi[i])) return CFW_ERR_BOUNDS;
    if (!(p->arm_phi > R(0.0)) || !(p->arm_x > R(0.0)) || !(p->arm_phi < p->trip_phi) || !(p->arm_x < p->trip_x))
        return CFW_ERR_ENVELOPE;
    if (p->secoc > 1u || (p->secoc && (p->secoc_window < 1u || p->secoc_window > 255u))) return CFW_ERR_SECOC;

    fw.p = *p;
    for (int i = 0; i < 4; ++i) {
        fw.r_ts[i] = R(1.0) / (p->ts_hi[i] - p->ts_lo[i]);
        fw.r_ref11[i] = R(1.0) / (p->ref11_hi[i] - p->ref11_lo[i]);
    }
    fw.period = (fw_real)p->period_s;
    fw.phi_obs.kind = p->observer;
    for (int i = 0; i < 21; ++i) fw.phi_obs.m[i] = p->phi_obs[i];
    fw.x_obs.kind = p->x_hoicd ? CFW_OBS_HOICD : CFW_OBS_NONE;
    for (int i = 0; i < 21; ++i) fw.x_obs.m[i] = i < 15 ? p->x_obs[i] : R(0.0);
    obs_reset(&fw.phi_obs, R(0.0));
    obs_reset(&fw.x_obs, R(0.0));

    static const secoc_t no_secoc; /* all zero */
    fw.sec = no_secoc;
    if (p->secoc) {
        aes128_expand(p->secoc_key, fw.sec.rk);
        cmac_subkeys(fw.sec.rk, fw.sec.k1, fw.sec.k2);
        fw.sec.len_rx = fd_length(p->encoder.dlc + 4u);
        fw.sec.len_force = fd_length(p->force.dlc + 4u);
        fw.sec.len_status = fd_length(p->status.dlc + 4u);
    }
    for (uint32_t i = 0; i < 16u; ++i) fw.p.secoc_key[i] = 0u; /* the expanded key is all the firmware keeps */

    crc_table_init();
    p01_check_init(&fw.enc_check, &p->encoder);
    p01_tx_init(&fw.force_tx, &p->force);
    p01_tx_init(&fw.status_tx, &p->status);

    cfw_telemetry_t zero = {0};
    fw.tm = zero;
    fw.tm.state = CFW_STATE_INIT;
    fw.tm.last_rx_status = CFW_RX_IGNORED;
    fw.tm.t_trip = NAN;
    fw.t_valid = -INFINITY;
    fw.good_run = 0u;
    fw.has_last_tick = fw.has_status = 0u;
    fw.t_last_tick = fw.t_status = 0.0;
    fw.ready = 1u;
    return CFW_OK;
}

/* ---- RX: the length check, then E2E_P01Check (bus/codec.py P01Receiver), then the firmware's bookkeeping ---- */

static uint32_t p01_check(p01_check_t *c, const uint8_t *data) {
    uint32_t max_delta = c->max_delta_counter;
    if (max_delta < CFW_P01_MAXCOUNTER) ++max_delta;
    c->max_delta_counter = (uint8_t)max_delta;
    uint32_t b1 = data[1];
    uint32_t received = b1 & 0x0Fu;
    uint8_t crc = crc_payload(c->start[received], data, fw.p.encoder.dlc);
    uint32_t status;
    if (crc != data[0] || (b1 & c->nibble_mask) != c->nibble || received > CFW_P01_MAXCOUNTER) {
        status = CFW_E2E_WRONGCRC; /* counter 15 is never sent: refused with the CRC failures */
    } else if (c->wait_for_first_data) {
        c->wait_for_first_data = 0u;
        c->max_delta_counter = (uint8_t)fw.p.max_delta_counter_init;
        c->last_valid_counter = (uint8_t)received;
        status = CFW_E2E_INITIAL;
    } else {
        int32_t delta = (int32_t)received - (int32_t)c->last_valid_counter;
        if (delta < 0) delta += (int32_t)CFW_P01_MAXCOUNTER + 1;
        if (delta == 0) {
            if (c->no_new_or_repeated_data_counter < CFW_P01_MAXCOUNTER) ++c->no_new_or_repeated_data_counter;
            status = CFW_E2E_REPEATED;
        } else if ((uint32_t)delta <= max_delta) {
            c->max_delta_counter = (uint8_t)fw.p.max_delta_counter_init;
            c->last_valid_counter = (uint8_t)received;
            c->lost_data = (uint8_t)(delta - 1);
            if (c->no_new_or_repeated_data_counter <= fw.p.max_no_new_or_repeated_data) {
                c->no_new_or_repeated_data_counter = 0u;
                if (c->sync_counter > 0u) {
                    --c->sync_counter;
                    status = CFW_E2E_SYNC;
                } else if (delta == 1) {
                    status = CFW_E2E_OK;
                } else {
                    status = CFW_E2E_OKSOMELOST;
                }
            } else {
                c->no_new_or_repeated_data_counter = 0u;
                c->sync_counter = (uint8_t)fw.p.sync_counter_init;
                status = CFW_E2E_SYNC;
            }
        } else {
            c->no_new_or_repeated_data_counter = 0u;
            c->sync_counter = (uint8_t)fw.p.sync_counter_init;
            if (c->sync_counter > 0u) {
                c->max_delta_counter = (uint8_t)fw.p.max_delta_counter_init;
                c->last_valid_counter = (uint8_t)received;
            }
            status = CFW_E2E_WRONGSEQUENCE;
        }
    }
    c->status = (uint8_t)status;
    return status;
}

/* E2E_P01Check with NewDataAvailable = FALSE, when no frame reached the check in this cycle */
static void p01_end_cycle(p01_check_t *c) {
    if (c->fresh) {
        c->fresh = 0u;
        return;
    }
    if (c->max_delta_counter < CFW_P01_MAXCOUNTER) ++c->max_delta_counter;
    if (c->no_new_or_repeated_data_counter < CFW_P01_MAXCOUNTER) ++c->no_new_or_repeated_data_counter;
    c->status = CFW_E2E_NONEWDATA;
    ++fw.tm.e2e_counts[CFW_E2E_NONEWDATA];
}

uint32_t cfw_receive(uint32_t can_id, const uint8_t *data, uint32_t len, double t) {
    if (!fw.ready || can_id != fw.p.encoder.can_id) return CFW_RX_IGNORED;
    if (data == NULL) len = 0u;
    if (fw.p.secoc) { /* refused before the E2E check: it breaks a run of good frames, as a CRC failure */
        uint32_t auth = secoc_verify(data, len);
        ++fw.tm.secoc_counts[auth];
        if (auth != CFW_SECOC_OK) {
            fw.tm.last_rx_status = CFW_RX_AUTH_FAILED;
            ++fw.tm.frames_rejected;
            fw.good_run = 0u;
            return CFW_RX_AUTH_FAILED;
        }
        len = fw.p.encoder.dlc; /* the authentic PDU */
    }
    uint32_t status;
    if (len != fw.p.encoder.dlc) {
        status = CFW_RX_BAD_LENGTH;
    } else {
        fw.enc_check.fresh = 1u;
        status = p01_check(&fw.enc_check, data);
    }
    ++fw.tm.e2e_counts[status];
    fw.tm.last_rx_status = status;
    if (status == CFW_E2E_OK || status == CFW_E2E_OKSOMELOST || status == CFW_E2E_INITIAL) {
        uint64_t v = 0u;
        for (uint32_t i = len; i-- > 0u;) v = (v << 8) | data[i];
        fw.tm.phi_meas = (fw_real)raw_of(v, &fw.p.phi) * fw.p.phi.scale + fw.p.phi.offset;
        fw.tm.x_meas = (fw_real)raw_of(v, &fw.p.x) * fw.p.x.scale + fw.p.x.offset;
        if (t - fw.t_valid > fw.p.timeout_s + 1e-9) fw.good_run = 0u; /* a gap longer than the timeout */
        fw.t_valid = t;
        ++fw.tm.frames_ok;
        ++fw.good_run;
        return status;
    }
    ++fw.tm.frames_rejected;
    fw.good_run = 0u;
    if (status == CFW_E2E_WRONGCRC)
        ++fw.tm.crc_errors;
    else if (status == CFW_E2E_REPEATED || status == CFW_E2E_WRONGSEQUENCE)
        ++fw.tm.counter_errors;
    else if (status == CFW_RX_BAD_LENGTH)
        ++fw.tm.length_errors;
    return status;
}

/* ---- the periodic task (controller/firmware.py Firmware.tick) ---- */

static void arm(int first) {
    int zero = first && fw.p.observer_init == CFW_INIT_ZERO;
    fw_real y_phi = zero ? R(0.0) : fw.tm.phi_meas;
    fw_real y_x = zero ? R(0.0) : fw.tm.x_meas;
    obs_reset(&fw.phi_obs, y_phi);
    obs_reset(&fw.x_obs, y_x);
    fw.tm.u_cmd = R(0.0);
    fw.tm.state = CFW_STATE_RUN;
}

static int inside_arm_envelope(void) {
    return FW_ABS(fw.tm.phi_meas) <= fw.p.arm_phi && FW_ABS(fw.tm.x_meas) <= fw.p.arm_x;
}

static fw_real run_control(void) {
    fw_real phi = fw.tm.phi_meas, x = fw.tm.x_meas;
    fw_real w = obs_update(&fw.phi_obs, phi, fw.tm.u_cmd); /* u_cmd: the force held over the last period */
    fw_real v = obs_update(&fw.x_obs, x, R(0.0));
    fw_real u = law(x, v, phi, w);
    if (!(-FW_BIG < u && u < FW_BIG)) { /* false for NaN and +-inf */
        ++fw.tm.nonfinite_faults;
        obs_reset(&fw.phi_obs, phi);
        obs_reset(&fw.x_obs, x);
        w = v = u = R(0.0);
    } else if (u > fw.p.u_max) {
        u = fw.p.u_max;
    } else if (u < -fw.p.u_max) {
        u = -fw.p.u_max;
    }
    fw.tm.phi_dot_hat = w;
    fw.tm.x_dot_hat = v;
    fw.tm.u_cmd = u;
    return u;
}

uint32_t cfw_tick(double now, const cfw_frame_t *rx, uint32_t n_rx, cfw_frame_t *tx, uint32_t tx_cap) {
    if (!fw.ready || tx == NULL || tx_cap < CFW_MAX_TX) return 0u;
    if (rx != NULL)
        for (uint32_t i = 0; i < n_rx; ++i) cfw_receive(rx[i].can_id, rx[i].data, rx[i].len, rx[i].t);
    double t = now;
    if (fw.has_last_tick && t - fw.t_last_tick > 1.5 * fw.p.period_s) ++fw.tm.tick_overruns;
    fw.t_last_tick = t;
    fw.has_last_tick = 1u;
    p01_end_cycle(&fw.enc_check); /* NONEWDATA when no encoder frame reached the check since the last tick */
    int stale = t - fw.t_valid > fw.p.timeout_s + 1e-9; /* tolerance: times are sums of float periods */
    uint32_t state = fw.tm.state;
    if (stale) fw.good_run = 0u;
    if (state != CFW_STATE_FAULT && fw.tm.frames_ok > 0u) { /* the interlock, on the latest usable measurement */
        uint32_t reason = CFW_TRIP_NONE;
        if (FW_ABS(fw.tm.phi_meas) > fw.p.trip_phi) reason |= CFW_TRIP_PHI;
        if (FW_ABS(fw.tm.x_meas) > fw.p.trip_x) reason |= CFW_TRIP_X;
        if (reason != CFW_TRIP_NONE) {
            fw.tm.state = state = CFW_STATE_FAULT;
            ++fw.tm.trips;
            fw.tm.trip_reason = reason;
            fw.tm.t_trip = t;
        }
    }
    if (state == CFW_STATE_RUN && stale) {
        fw.tm.state = state = CFW_STATE_SAFE;
        ++fw.tm.timeouts;
    } else if (state == CFW_STATE_INIT && fw.tm.frames_ok > 0u && !stale) {
        if (inside_arm_envelope()) {
            arm(1);
            state = CFW_STATE_RUN;
        } else {
            ++fw.tm.arm_refusals;
        }
    } else if (state == CFW_STATE_SAFE && fw.good_run >= fw.p.rearm_frames && !stale) {
        if (inside_arm_envelope()) {
            arm(0);
            state = CFW_STATE_RUN;
        } else {
            ++fw.tm.arm_refusals;
        }
    }
    fw_real u;
    uint32_t mode;
    if (state == CFW_STATE_RUN) {
        u = run_control();
        mode = CFW_MODE_RUN;
    } else {
        fw.tm.u_cmd = u = R(0.0);
        mode = state == CFW_STATE_FAULT ? CFW_MODE_FAULT : CFW_MODE_SAFE;
    }
    uint64_t body = field(&fw.p.force_n, quantise(&fw.p.force_n, u))
                    | field(&fw.p.mode, quantise_count(&fw.p.mode, mode));
    finish(&tx[0], &fw.p.force, &fw.force_tx, body, t);
    uint32_t n = 1u;
    if (!fw.has_status || t >= fw.t_status) {
        body = field(&fw.p.st_state, quantise_count(&fw.p.st_state, state))
               | field(&fw.p.st_crc, quantise_count(&fw.p.st_crc, fw.tm.crc_errors))
               | field(&fw.p.st_counter, quantise_count(&fw.p.st_counter, fw.tm.counter_errors))
               | field(&fw.p.st_timeouts, quantise_count(&fw.p.st_timeouts, fw.tm.timeouts))
               | field(&fw.p.st_overruns, quantise_count(&fw.p.st_overruns, fw.tm.tick_overruns))
               | field(&fw.p.st_trip, quantise_count(&fw.p.st_trip, fw.tm.trip_reason));
        finish(&tx[1], &fw.p.status, &fw.status_tx, body, t);
        fw.t_status = t + fw.p.status_period_s;
        fw.has_status = 1u;
        n = 2u;
    }
    if (fw.p.secoc) {
        secoc_protect(&tx[0], fw.p.secoc_data_id[1], &fw.sec.fv_force, fw.sec.len_force);
        if (n == 2u) secoc_protect(&tx[1], fw.p.secoc_data_id[2], &fw.sec.fv_status, fw.sec.len_status);
    }
    return n;
}

fw_real cfw_law(fw_real x, fw_real x_dot, fw_real phi, fw_real phi_dot) {
    return fw.ready ? law(x, x_dot, phi, phi_dot) : R(0.0);
}

const cfw_telemetry_t *cfw_telemetry(void) { return &fw.tm; }

void cfw_secoc_freshness(uint32_t fv[3]) {
    fv[0] = fw.sec.fv_rx;
    fv[1] = fw.sec.fv_force;
    fv[2] = fw.sec.fv_status;
}

void cfw_secoc_set_freshness(const uint32_t fv[3]) {
    fw.sec.fv_rx = fv[0];
    fw.sec.fv_force = fv[1];
    fw.sec.fv_status = fv[2];
    fw.sec.rx_misses = 0u;
    fw.sec.rx_pending = 0u;
    fw.sec.rx_joined = 0u;
}

uint32_t cfw_abi_size(uint32_t which) {
    switch (which) {
    case 0: return (uint32_t)sizeof(cfw_params_t);
    case 1: return (uint32_t)sizeof(cfw_frame_t);
    case 2: return (uint32_t)sizeof(cfw_telemetry_t);
    case 3: return (uint32_t)sizeof(fw_real);
    default: return 0u;
    }
}
