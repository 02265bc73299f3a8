/* STM32N6570-DK startup (skeleton: compiles and links; not yet run on a board).
 *
 * Same shape as boards/an547/startup.c without semihosting: enable the FPU/MVE, copy .data,
 * zero .bss (the arena with it), call main() with no arguments, so the harness uses the
 * vectors linked into the image. printf goes to USART1 through _write (uart.c). Not done
 * here, and needed on silicon: clock tree (the core runs from HSI at 64 MHz after reset),
 * RCC enable of USART1 and GPIO port E, PE5/PE6 in alternate function 7 (ST-LINK virtual
 * COM port), and the signed boot header. */
#include <stdint.h>

#include "board.h"
#include "uart.h"

extern uint32_t __data_load__, __data_start__, __data_end__, __bss_start__, __bss_end__, __stack_top__;
extern int main(int argc, char **argv);

void Reset_Handler(void);
void Fault_Handler(void);
void SysTick_Handler(void);

typedef void (*ev_vector)(void);
typedef union {
    ev_vector handler;
    uint32_t *stack;
} ev_vector_entry;

__attribute__((section(".vectors"), used)) const ev_vector_entry ev_vector_table[16] = {
    {.stack = &__stack_top__}, {Reset_Handler}, {Fault_Handler}, {Fault_Handler}, {Fault_Handler},
    {Fault_Handler}, {Fault_Handler}, {Fault_Handler}, {0}, {0}, {0}, {Fault_Handler}, {Fault_Handler},
    {0}, {Fault_Handler}, {SysTick_Handler},
};

#define CPACR (*(volatile uint32_t *)0xE000ED88u)
#define SYST_CSR (*(volatile uint32_t *)0xE000E010u)
#define SYST_RVR (*(volatile uint32_t *)0xE000E014u)
#define SYST_CVR (*(volatile uint32_t *)0xE000E018u)
#define SYSTICK_RELOAD 0x00FFFFFFu

static volatile uint32_t ev_systick_wraps;
static char *ev_no_args[1] = {0};

void _init(void);
void _fini(void);
void _init(void)
{
}
void _fini(void)
{
}

void Reset_Handler(void)
{
    uint32_t *src = &__data_load__;
    uint32_t *dst;
    int status;
    CPACR |= (0xFu << 20);
    __asm__ volatile("dsb\n\tisb" ::: "memory");
    for (dst = &__data_start__; dst < &__data_end__;) {
        *dst++ = *src++;
    }
    for (dst = &__bss_start__; dst < &__bss_end__;) {
        *dst++ = 0u;
    }
    ev_uart_init();
    status = main(0, ev_no_args);
    for (;;) { /* nowhere to return to: park, keeping the status visible to a debugger */
        __asm__ volatile("" : : "r"(status));
        __asm__ volatile("wfi");
    }
}

void Fault_Handler(void)
{
    for (;;) {
        __asm__ volatile("bkpt 0");
    }
}

void SysTick_Handler(void)
{
    ev_systick_wraps++;
}

void ev_board_init(void)
{
    uint32_t spins;
    SYST_RVR = SYSTICK_RELOAD;
    SYST_CVR = 0u;
    SYST_CSR = 7u; /* enable, interrupt on wrap, processor clock */
    /* The current value reads 0 until the first reload; wait for it (bounded) so the first
     * reading is not taken as a full period, then start the wrap count from there. */
    for (spins = 0; SYST_CVR == 0u && spins < 1000000u; ++spins) {
    }
    ev_systick_wraps = 0u;
}

uint64_t ev_board_ticks(void)
{
    uint32_t wraps, cvr;
    do {
        wraps = ev_systick_wraps;
        cvr = SYST_CVR;
    } while (wraps != ev_systick_wraps);
    return (uint64_t)wraps * (SYSTICK_RELOAD + 1u) + (SYSTICK_RELOAD - cvr);
}

uint32_t ev_board_tick_hz(void)
{
    return 64000000u; /* HSI after reset; the clock setup this skeleton lacks would change it */
}
