/* The bus model's per-frame integer computations in C, as a CPython extension (bus/fast.py builds and loads
 * it; bus/timing.py and bus/codec.py keep the Python versions, which the tests compare it with bit for bit):
 *
 *   stuff_bits(can_id, data) -> int  stuff bits of a classical base-format data frame, SOF through the CRC
 *                                    sequence (ISO 11898-1: after five equal bits the transmitter inserts one of
 *                                    the other value, which counts towards the next run)
 *   crc8(crc, data, start) -> int    the CRC-8 of E2E Profile 1 (SAE J1850 polynomial 0x1D, no reflection, no
 *                                    final XOR here) continued from register crc over data[start:]
 *   fd_wire(can_id, data, brs, esi) -> (bits, bits through BRS, data-phase bits)
 *                                    a CAN FD base-format frame's bit counts, stuff bits included
 *                                    (ISO 11898-1:2015), as bus.timing._fd_wire
 *
 * Integers only: no floating point, so the results are the same on every platform.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <stdint.h>

#define CRC15_POLY 0x4599u
#define CRC8_POLY 0x1Du

static uint8_t crc8_table[256];

typedef struct {
    unsigned crc;    /* CRC-15 register */
    int value;       /* value of the current run of equal bits (-1 before the first bit) */
    int count;       /* length of that run */
    long stuffs;     /* stuff bits so far */
} stuffer;

/* one bit of the stuffed part (SOF through the data field): it enters the CRC and the run count */
static void feed(stuffer *s, int bit, int crc) {
    if (crc) {
        unsigned top = ((s->crc >> 14) & 1u) ^ (unsigned)bit;
        s->crc = (s->crc << 1) & 0x7FFFu;
        if (top)
            s->crc ^= CRC15_POLY;
    }
    if (bit == s->value) {
        s->count += 1;
    } else {
        s->value = bit;
        s->count = 1;
    }
    if (s->count == 5) { /* a stuff bit of the other value: it starts the next run */
        s->stuffs += 1;
        s->value = 1 - s->value;
        s->count = 1;
    }
}

static PyObject *stuff_bits(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "stuff_bits(can_id, data) takes 2 arguments");
        return NULL;
    }
    long can_id = PyLong_AsLong(args[0]);
    if (can_id == -1 && PyErr_Occurred())
        return NULL;
    Py_buffer buf;
    if (PyObject_GetBuffer(args[1], &buf, PyBUF_SIMPLE) < 0)
        return NULL;
    if (can_id < 0 || can_id > 0x7FF || buf.len > 8) {
        PyBuffer_Release(&buf);
        PyErr_Format(PyExc_ValueError, "stuff_bits: an 11-bit identifier and at most 8 bytes, got %ld and %zd",
                     can_id, buf.len);
        return NULL;
    }
    const unsigned char *data = (const unsigned char *)buf.buf;
    int dlc = (int)buf.len;
    stuffer s = {0u, -1, 0, 0};
    feed(&s, 0, 1); /* SOF */
    for (int i = 10; i >= 0; --i)
        feed(&s, (int)((can_id >> i) & 1), 1);
    for (int i = 0; i < 3; ++i) /* RTR, IDE, r0: dominant */
        feed(&s, 0, 1);
    for (int i = 3; i >= 0; --i)
        feed(&s, (dlc >> i) & 1, 1);
    for (int k = 0; k < dlc; ++k)
        for (int i = 7; i >= 0; --i)
            feed(&s, (data[k] >> i) & 1, 1);
    unsigned crc = s.crc;
    for (int i = 14; i >= 0; --i) /* the CRC sequence is stuffed too */
        feed(&s, (int)((crc >> i) & 1u), 0);
    PyBuffer_Release(&buf);
    return PyLong_FromLong(s.stuffs);
}

#define FD_ARBITRATION_BITS 17 /* SOF, 11 ID bits, RRS, IDE, FDF, res, BRS: the bits at the nominal rate */

/* bus.timing._fd_wire of a CAN FD base-format frame: (all bits with the 3-bit IFS, bits through BRS, bits of the
 * data phase). Dynamic stuffing runs from SOF through the last data bit; a stuff bit after the first 16 bits is
 * sent at the data rate, and where the last data bit ends a run of five the fixed stuff bit that opens the stuff
 * count takes the dynamic one's place. Then 17 arbitration bits, 5 control bits (ESI, DLC), the data, the CRC
 * field (stuff count, CRC-17 or CRC-21 with its fixed stuff bits, delimiter: 28 or 33 bits), 9 bits of ACK and
 * EOF. */
static PyObject *fd_wire(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "fd_wire(can_id, data, brs, esi) takes 4 arguments");
        return NULL;
    }
    long can_id = PyLong_AsLong(args[0]);
    if (can_id == -1 && PyErr_Occurred())
        return NULL;
    int brs = PyObject_IsTrue(args[2]), esi = PyObject_IsTrue(args[3]);
    if (brs < 0 || esi < 0)
        return NULL;
    Py_buffer buf;
    if (PyObject_GetBuffer(args[1], &buf, PyBUF_SIMPLE) < 0)
        return NULL;
    static const signed char dlc_of[65] = {
        0, 1, 2, 3, 4, 5, 6, 7, 8, -1, -1, -1, 9, -1, -1, -1, 10, -1, -1, -1, 11, -1, -1, -1, 12,
        -1, -1, -1, -1, -1, -1, -1, 13, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, 14,
        -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, 15};
    if (can_id < 0 || can_id > 0x7FF || buf.len > 64 || dlc_of[buf.len] < 0) {
        PyBuffer_Release(&buf);
        PyErr_Format(PyExc_ValueError, "fd_wire: an 11-bit identifier and a CAN FD length, got %ld and %zd",
                     can_id, buf.len);
        return NULL;
    }
    const unsigned char *data = (const unsigned char *)buf.buf;
    Py_ssize_t n_data = buf.len;
    int dlc = dlc_of[n_data];
    int header[22], n = 0;
    header[n++] = 0; /* SOF */
    for (int i = 10; i >= 0; --i)
        header[n++] = (int)((can_id >> i) & 1);
    header[n++] = 0; /* RRS */
    header[n++] = 0; /* IDE */
    header[n++] = 1; /* FDF */
    header[n++] = 0; /* res */
    header[n++] = brs;
    header[n++] = esi;
    for (int i = 3; i >= 0; --i)
        header[n++] = (dlc >> i) & 1;
    int value = -1, count = 0, last = 0;
    long stuffs = 0, before_brs = 0, index = 0;
    for (Py_ssize_t k = -1; k < n_data; ++k) {
        int bits = k < 0 ? n : 8;
        for (int i = 0; i < bits; ++i, ++index) {
            int bit = k < 0 ? header[i] : (data[k] >> (7 - i)) & 1;
            if (bit == value) {
                count += 1;
            } else {
                value = bit;
                count = 1;
            }
            last = 0;
            if (count == 5) { /* a stuff bit of the other value follows: it starts the next run */
                stuffs += 1;
                value = 1 - value;
                count = 1;
                last = 1;
                if (index < FD_ARBITRATION_BITS - 1)
                    before_brs += 1;
            }
        }
    }
    PyBuffer_Release(&buf);
    stuffs -= last;
    long arb = FD_ARBITRATION_BITS + before_brs;
    long fast = 5 + 8 * (long)n_data + stuffs - before_brs + (n_data <= 16 ? 28 : 33);
    return Py_BuildValue("(lll)", arb + fast + 9 + 3, arb, fast);
}

static PyObject *crc8(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "crc8(crc, data, start) takes 3 arguments");
        return NULL;
    }
    long crc = PyLong_AsLong(args[0]);
    if (crc == -1 && PyErr_Occurred())
        return NULL;
    Py_ssize_t start = PyLong_AsSsize_t(args[2]);
    if (start == -1 && PyErr_Occurred())
        return NULL;
    Py_buffer buf;
    if (PyObject_GetBuffer(args[1], &buf, PyBUF_SIMPLE) < 0)
        return NULL;
    if (crc < 0 || crc > 0xFF || start < 0 || start > buf.len) {
        Py_ssize_t len = buf.len;
        PyBuffer_Release(&buf);
        PyErr_Format(PyExc_ValueError, "crc8: register 0..255 and start 0..%zd, got %ld and %zd", len, crc, start);
        return NULL;
    }
    const unsigned char *data = (const unsigned char *)buf.buf;
    unsigned r = (unsigned)crc;
    for (Py_ssize_t k = start; k < buf.len; ++k)
        r = crc8_table[r ^ data[k]];
    PyBuffer_Release(&buf);
    return PyLong_FromLong((long)r);
}

static PyMethodDef methods[] = {
    {"stuff_bits", (PyCFunction)(void (*)(void))stuff_bits, METH_FASTCALL,
     "stuff_bits(can_id, data): stuff bits of a base-format data frame, SOF through the CRC sequence"},
    {"crc8", (PyCFunction)(void (*)(void))crc8, METH_FASTCALL,
     "crc8(crc, data, start): the CRC-8 (0x1D) register continued over data[start:]"},
    {"fd_wire", (PyCFunction)(void (*)(void))fd_wire, METH_FASTCALL,
     "fd_wire(can_id, data, brs, esi): (bits with the IFS, bits through BRS, data-phase bits) of a CAN FD frame"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "bus._fastbus", NULL, -1, methods, NULL, NULL, NULL,
                                     NULL};

PyMODINIT_FUNC PyInit__fastbus(void) {
    for (unsigned i = 0; i < 256; ++i) {
        unsigned c = i;
        for (int b = 0; b < 8; ++b)
            c = (c & 0x80u) ? ((c << 1) ^ CRC8_POLY) & 0xFFu : (c << 1) & 0xFFu;
        crc8_table[i] = (uint8_t)c;
    }
    return PyModule_Create(&module);
}
