/* An SLCAN (Lawicel) responder over the UART: what a USB-CAN adapter's firmware does. It answers the commands
 * python-can's slcan driver sends (open O / listen L, close C, bit rate S0..S8 and s, the empty line, version V,
 * serial number N, status flags F, timestamps Z), takes t (11-bit) and T (29-bit) frames while open (Lawicel's
 * acknowledgement z / Z, or BELL when closed or malformed) and sends frames as t / T lines. */
#ifndef SLCAN_H
#define SLCAN_H

#include <stdint.h>

#define SLCAN_MAX_LINE 40u /* the longest command: T + 8 + 1 + 16 = 26 characters */

/* Called for every well-formed frame received while the channel is open. */
typedef void (*slcan_frame_fn)(uint32_t id, int extended, const uint8_t *data, uint32_t len);

void slcan_init(slcan_frame_fn on_frame);
/* Feed received bytes; a complete line is answered at once. */
void slcan_feed(uint8_t byte);
/* Send one frame as a t / T line. */
void slcan_send(uint32_t id, int extended, const uint8_t *data, uint32_t len);
/* 1 between O (or L) and C. */
int slcan_is_open(void);

#endif
