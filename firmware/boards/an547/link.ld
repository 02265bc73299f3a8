/* QEMU mps3-an547 memory map (REFERENCE.md sec. 4). Code and vectors in ITCM, weights in
 * QSPI (read-only at run time, like the STM32N6's external flash), data/bss in DTCM with the
 * heap above them growing toward the stack, the activation arena and harness I/O buffers
 * in SRAM2. */
MEMORY
{
    ITCM  (rx)  : ORIGIN = 0x00000000, LENGTH = 512K
    SRAM  (rwx) : ORIGIN = 0x01000000, LENGTH = 2M
    DTCM  (rw)  : ORIGIN = 0x20000000, LENGTH = 512K
    SRAM2 (rw)  : ORIGIN = 0x21000000, LENGTH = 4M
    QSPI  (r)   : ORIGIN = 0x28000000, LENGTH = 8M
}

ENTRY(Reset_Handler)

SECTIONS
{
    .text :
    {
        KEEP(*(.vectors))
        *(.text*)
        *(.rodata*)
        KEEP(*(.init))
        KEEP(*(.fini))
        . = ALIGN(4);
    } > ITCM

    .ARM.exidx : { *(.ARM.exidx* .gnu.linkonce.armexidx.*) } > ITCM

    .edgevio_weights (READONLY) :
    {
        . = ALIGN(16);
        KEEP(*(.edgevio_weights*))
        . = ALIGN(16);
        KEEP(*(.edgevio_vectors*))
    } > QSPI

    .data :
    {
        . = ALIGN(4);
        __data_start__ = .;
        *(.data*)
        . = ALIGN(4);
        __data_end__ = .;
    } > DTCM AT > ITCM
    __data_load__ = LOADADDR(.data);

    .bss (NOLOAD) :
    {
        . = ALIGN(4);
        __bss_start__ = .;
        *(.bss*)
        *(COMMON)
        . = ALIGN(4);
        __bss_end__ = .;
    } > DTCM

    /* Not zeroed at reset (NOLOAD): every arena and I/O byte is written before it is read. */
    .edgevio_arena (NOLOAD) :
    {
        . = ALIGN(16);
        *(.edgevio_arena*)
        . = ALIGN(16);
        *(.edgevio_io*)
    } > SRAM2

    /* newlib-rdimon's _sbrk grows the heap from `end` up to the current stack pointer,
     * so the heap must sit below the stack in the same region. */
    .heap (NOLOAD) :
    {
        . = ALIGN(8);
        end = .;
        __end__ = .;
    } > DTCM

    __stack_top__ = ORIGIN(DTCM) + LENGTH(DTCM);
}
