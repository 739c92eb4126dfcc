/* The processor-in-the-loop protocol: CAN frames on reserved 29-bit IDs (0x1FFF0000 and up) that ride the SLCAN
 * link beside the rig's own frames (docs/pil.md has the sequence). All values little-endian. */
#ifndef PIL_H
#define PIL_H

/* host -> target */
#define PIL_ID_PARAMS 0x1FFF0000u /* + n (n < 0x400): bytes [8n, 8n + 8) of the cfw_params_t image */
#define PIL_ID_INFO 0x1FFFFF00u   /* no data: answer PIL_ID_INFO_REPLY */
#define PIL_ID_INIT 0x1FFFFF01u   /* u32 byte count: cfw_init on the parameters received, answer PIL_ID_INIT_REPLY */
#define PIL_ID_RXTIME 0x1FFFFF02u /* double: arrival time of the next frame of another ID */
#define PIL_ID_TICK 0x1FFFFF03u   /* double: cfw_tick at this time on the frames received since the last tick */
#define PIL_ID_DUMP 0x1FFFFF04u   /* no data: the frames still held go through cfw_receive, then the telemetry */
#define PIL_ID_ECHO 0x1FFFFF05u   /* u8 1 / 0: send every frame of another ID straight back instead (link test) */
#define PIL_ID_MATH 0x1FFFFF06u   /* double x: answer PIL_ID_MATH_SIN and _COS, the core's sin and cos of (fw_real)x */
#define PIL_ID_START 0x1FFFFF07u  /* u32 period, u32 phase (timer counts): real time, ticking on SysTick at the
                                   * period, the first tick `phase` after the first frame of another ID */
#define PIL_ID_STOP 0x1FFFFF08u   /* no data: stop ticking; answer PIL_ID_STOPPED */
#define PIL_ID_FAULT_TEST 0x1FFFFF0Fu /* "FAULT!": read an unmapped address (tests the HardFault report) */
/* target -> host */
#define PIL_ID_INFO_REPLY 0x1FFFFF80u /* u8 ABI version, u8 sizeof(fw_real), u16 sizeof(cfw_params_t),
                                       * u16 sizeof(cfw_telemetry_t), u16 stack size */
#define PIL_ID_INIT_REPLY 0x1FFFFF81u /* i32 cfw_init's result (or PIL_ERR_LENGTH), u32 sizeof(cfw_params_t) */
#define PIL_ID_END 0x1FFFFF82u        /* end of tick: u32 SysTick counts spent in cfw_tick, u32 tick number */
#define PIL_ID_STACK 0x1FFFFF83u      /* after a dump: u32 stack bytes used at most, u32 receive ring overruns */
#define PIL_ID_MATH_SIN 0x1FFFFF84u   /* sizeof(fw_real) bytes */
#define PIL_ID_MATH_COS 0x1FFFFF85u
#define PIL_ID_STOPPED 0x1FFFFF86u    /* u32 ticks run, u32 ticks lost (SysTick interrupts that merged) */
#define PIL_ID_ERROR 0x1FFFFF8Eu      /* u32 PIL_ERR_*, u32 detail */
#define PIL_ID_TICK_TM 0x1FFFFF90u    /* + i: the tick's telemetry (pil_tick_tm_t), 8 bytes a frame */
#define PIL_ID_DUMP_TM 0x1FFFFFA0u    /* + i: the whole cfw_telemetry_t, 8 bytes a frame */
#define PIL_ID_FAULT 0x1FFFFFF0u      /* + 0..2: HardFault: pc, lr | xPSR, CFSR | HFSR, fault address */

#define PIL_ERR_LENGTH -100      /* PIL_ID_INIT's byte count is not sizeof(cfw_params_t) */
#define PIL_ERR_NOT_READY 1u     /* a tick before a successful init */
#define PIL_ERR_NO_RXTIME 2u     /* a frame without a PIL_ID_RXTIME before it */
#define PIL_ERR_RX_FULL 3u       /* more frames in one tick than the firmware holds */
#define PIL_ERR_PARAMS_RANGE 4u  /* a parameter chunk beyond the struct */
#define PIL_ERR_BAD_LENGTH 5u    /* a reserved frame of the wrong length */

#endif
