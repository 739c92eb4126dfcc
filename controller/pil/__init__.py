"""Processor-in-the-loop: the C firmware as Cortex-M4F machine code in QEMU's mps2-an386, driven over SLCAN.

``image`` builds the ELF (the core and controller/c/bsp/), ``target`` runs it in QEMU, ``protocol_bufsocket`` is
the pyserial URL handler the link uses, and ``link.QemuFirmware`` is the firmware with ``Firmware``'s interface
that the rig ticks (docs/pil.md).
"""
