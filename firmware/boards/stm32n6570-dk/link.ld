/* STM32N6570-DK, first-stage boot image (skeleton: links, not yet run on a board).
 * The N6 boot ROM copies the image from external flash into AXISRAM2 at 0x34180400 (after a
 * 1 KiB header added by ST's signing tool) and jumps to its vector table; that region (511 KiB)
 * holds code, weights and the embedded test vectors. The lower half of AXISRAM2 holds data,
 * bss, the activation arena, the heap and the stack. Larger weights belong in the memory-
 * mapped Octo-SPI flash at 0x70000000, which needs the XSPI set up first (not done here). */
MEMORY
{
    FSBL (rx) : ORIGIN = 0x34180400, LENGTH = 511K
    RAM  (rw) : ORIGIN = 0x34100000, LENGTH = 512K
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
        . = ALIGN(16);
        KEEP(*(.edgevio_weights*))
        KEEP(*(.edgevio_vectors*))
        . = ALIGN(4);
    } > FSBL

    .ARM.exidx : { *(.ARM.exidx* .gnu.linkonce.armexidx.*) } > FSBL

    .data :
    {
        . = ALIGN(4);
        __data_start__ = .;
        *(.data*)
        . = ALIGN(4);
        __data_end__ = .;
    } > RAM AT > FSBL
    __data_load__ = LOADADDR(.data);

    .bss (NOLOAD) :
    {
        . = ALIGN(4);
        __bss_start__ = .;
        *(.bss*)
        *(COMMON)
        . = ALIGN(16);
        *(.edgevio_arena*)
        . = ALIGN(16);
        *(.edgevio_io*)
        . = ALIGN(4);
        __bss_end__ = .;
    } > RAM

    .heap (NOLOAD) :
    {
        . = ALIGN(8);
        end = .;
        __end__ = .;
    } > RAM

    __stack_top__ = ORIGIN(RAM) + LENGTH(RAM);
}
