/* Serial validation harness: the model behind the UART, driven by `edgevio validate`.
 *
 * Replaces main.c on a board (or QEMU mps3-an547 with UART0 on a loopback socket). Frames,
 * both ways (edgevio/serial/protocol.py is the host side):
 *     0xA5 0x5A | type (1 byte) | length (u32 LE) | payload | CRC-32 (u32 LE)
 * with the CRC (zlib's CRC-32) over type, length and payload. Requests and replies:
 *     'I' -> 'i' "EVSH1\0" u32 inputs, outputs, steps, arena bytes, tick_hz, then one u32
 *            per input size and per output size
 *     'R' inputs (program order, concatenated) -> 'r' u32 ticks high, u32 ticks low, outputs
 *     'Q' -> 'q' and main returns 0
 *     anything malformed -> 'e' one code byte and an ASCII reason
 * Every wait is bounded: silence for EV_SERIAL_IDLE_POLLS x EV_SERIAL_SPINS polls ends the
 * harness (exit 3), a frame that stops midway is dropped. No allocation, no floating point. */
#include <stdint.h>
#include <string.h>

#include "board.h"
#include "model.h"
#include "uart.h"

#ifndef EV_SERIAL_SPINS
#define EV_SERIAL_SPINS 50000000u
#endif
#ifndef EV_SERIAL_IDLE_POLLS
#define EV_SERIAL_IDLE_POLLS 200u
#endif
#define EV_MAX_IO (EDGEVIO_MAX_IO_BYTES)

#if defined(__GNUC__)
#define EV_IO __attribute__((section(".edgevio_io"), aligned(16)))
#else
#define EV_IO
#endif

/* inputs then outputs, each in program order: one buffer for the frame payloads */
static uint8_t ev_payload[EV_MAX_IO + 64] EV_IO;
static int8_t ev_outputs_buf[EV_MAX_IO] EV_IO;

static uint32_t crc32_update(uint32_t crc, const uint8_t *p, uint32_t n)
{
    uint32_t i;
    int k;
    crc = ~crc;
    for (i = 0; i < n; ++i) {
        crc ^= p[i];
        for (k = 0; k < 8; ++k) {
            crc = (crc >> 1) ^ (0xEDB88320u & (0u - (crc & 1u)));
        }
    }
    return ~crc;
}

static void put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
}

static uint32_t get_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

static void send_frame(uint8_t type, const uint8_t *payload, uint32_t n)
{
    uint8_t head[7];
    uint8_t tail[4];
    uint32_t crc;
    head[0] = 0xA5u;
    head[1] = 0x5Au;
    head[2] = type;
    put_u32(head + 3, n);
    crc = crc32_update(0u, head + 2, 5u);
    crc = crc32_update(crc, payload, n);
    put_u32(tail, crc);
    ev_uart_write(head, 7u);
    ev_uart_write(payload, n);
    ev_uart_write(tail, 4u);
}

static void send_error(uint8_t code, const char *reason)
{
    uint8_t msg[64];
    uint32_t n = 0;
    msg[n++] = code;
    while (*reason != '\0' && n < sizeof(msg)) {
        msg[n++] = (uint8_t)*reason++;
    }
    send_frame('e', msg, n);
}

/* One byte within the frame (bounded), or -1. */
static int get_byte(void)
{
    return ev_uart_getc(EV_SERIAL_SPINS);
}

/* Wait for the sync bytes; -1 when the line stays idle too long. */
static int wait_sync(void)
{
    uint32_t idle = 0;
    int prev = -1;
    for (;;) {
        const int c = ev_uart_getc(EV_SERIAL_SPINS);
        if (c < 0) {
            if (++idle >= EV_SERIAL_IDLE_POLLS) {
                return -1;
            }
            continue;
        }
        idle = 0;
        if (prev == 0xA5 && c == 0x5A) {
            return 0;
        }
        prev = c;
    }
}

static int read_n(uint8_t *dst, uint32_t n)
{
    uint32_t i;
    for (i = 0; i < n; ++i) {
        const int c = get_byte();
        if (c < 0) {
            return 0;
        }
        dst[i] = (uint8_t)c;
    }
    return 1;
}

static uint32_t append_u32(uint8_t *buf, uint32_t n, uint32_t v)
{
    put_u32(buf + n, v);
    return n + 4u;
}

static void send_info(void)
{
    uint8_t info[6 + 4 * (5 + EDGEVIO_NUM_INPUTS + EDGEVIO_NUM_OUTPUTS)];
    uint32_t n = 6;
    int32_t i;
    memcpy(info, "EVSH1", 6);
    n = append_u32(info, n, EDGEVIO_NUM_INPUTS);
    n = append_u32(info, n, EDGEVIO_NUM_OUTPUTS);
    n = append_u32(info, n, EDGEVIO_NUM_STEPS);
    n = append_u32(info, n, EDGEVIO_ARENA_BYTES);
    n = append_u32(info, n, ev_board_tick_hz());
    for (i = 0; i < EDGEVIO_NUM_INPUTS; ++i) {
        n = append_u32(info, n, (uint32_t)edgevio_input_bytes[i]);
    }
    for (i = 0; i < EDGEVIO_NUM_OUTPUTS; ++i) {
        n = append_u32(info, n, (uint32_t)edgevio_output_bytes[i]);
    }
    send_frame('i', info, n);
}

static void run_inference(uint32_t n)
{
    const int8_t *inputs[EDGEVIO_NUM_INPUTS];
    int8_t *outputs[EDGEVIO_NUM_OUTPUTS];
    uint32_t in_total = 0, out_total = 0, off;
    uint64_t t0, ticks;
    int32_t i;
    for (i = 0; i < EDGEVIO_NUM_INPUTS; ++i) {
        inputs[i] = (const int8_t *)(const void *)(ev_payload + in_total);
        in_total += (uint32_t)edgevio_input_bytes[i];
    }
    if (n != in_total) {
        send_error(2u, "input size differs from the model's");
        return;
    }
    for (i = 0; i < EDGEVIO_NUM_OUTPUTS; ++i) {
        outputs[i] = ev_outputs_buf + out_total;
        out_total += (uint32_t)edgevio_output_bytes[i];
    }
    t0 = ev_board_ticks();
    edgevio_model_run_v(inputs, outputs, NULL, NULL);
    ticks = ev_board_ticks() - t0;
    /* the reply reuses the payload buffer: the inputs are no longer needed */
    put_u32(ev_payload, (uint32_t)(ticks >> 32));
    put_u32(ev_payload + 4, (uint32_t)(ticks & 0xFFFFFFFFu));
    for (off = 0; off < out_total; ++off) {
        ev_payload[8u + off] = (uint8_t)ev_outputs_buf[off];
    }
    send_frame('r', ev_payload, 8u + out_total);
}

int main(void)
{
    ev_board_init();
    ev_uart_init();
    for (;;) {
        uint8_t head[5], tail[4];
        uint32_t n, crc;
        if (wait_sync() != 0) {
            return 3;
        }
        if (!read_n(head, 5u)) {
            continue;  /* the frame stopped midway: drop it */
        }
        n = get_u32(head + 1);
        if (n > sizeof(ev_payload)) {
            send_error(1u, "frame longer than the harness buffer");
            continue;
        }
        if (!read_n(ev_payload, n) || !read_n(tail, 4u)) {
            continue;
        }
        crc = crc32_update(crc32_update(0u, head, 5u), ev_payload, n);
        if (crc != get_u32(tail)) {
            send_error(3u, "CRC mismatch");
            continue;
        }
        if (head[0] == 'I') {
            send_info();
        } else if (head[0] == 'R') {
            run_inference(n);
        } else if (head[0] == 'Q') {
            send_frame('q', ev_payload, 0u);
            return 0;
        } else {
            send_error(4u, "unknown request type");
        }
    }
}
