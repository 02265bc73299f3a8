/* Cortex-M55 startup for QEMU mps3-an547: vector table, reset, semihosting argv, SysTick.
 *
 * Reset enables CP10/CP11 before any FP/MVE instruction, copies .data from its load
 * address, zeroes .bss, opens newlib's semihosting handles, fetches the command line QEMU
 * was given (-semihosting-config arg=...) and exits with main's return value, which QEMU
 * turns into its own exit status. Faults exit with status 99 so a test never hangs.
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "board.h"

extern uint32_t __data_load__, __data_start__, __data_end__, __bss_start__, __bss_end__, __stack_top__;
extern int main(int argc, char **argv);
extern void initialise_monitor_handles(void);
extern void _exit(int status);

void Reset_Handler(void);
void Fault_Handler(void);
void SysTick_Handler(void);

typedef void (*ev_vector)(void);

/* Entry 0 is the initial stack pointer; the union keeps an object address and handler
 * addresses in one table without a pointer cast ISO C forbids. */
typedef union {
    ev_vector handler;
    uint32_t *stack;
} ev_vector_entry;

__attribute__((section(".vectors"), used)) const ev_vector_entry ev_vector_table[16] = {
    {.stack = &__stack_top__},
    {Reset_Handler},
    {Fault_Handler}, /* NMI */
    {Fault_Handler}, /* HardFault */
    {Fault_Handler}, /* MemManage */
    {Fault_Handler}, /* BusFault */
    {Fault_Handler}, /* UsageFault */
    {Fault_Handler}, /* SecureFault */
    {0}, {0}, {0},
    {Fault_Handler}, /* SVC */
    {Fault_Handler}, /* DebugMon */
    {0},
    {Fault_Handler}, /* PendSV */
    {SysTick_Handler},
};

#define CPACR (*(volatile uint32_t *)0xE000ED88u)
#define SYST_CSR (*(volatile uint32_t *)0xE000E010u)
#define SYST_RVR (*(volatile uint32_t *)0xE000E014u)
#define SYST_CVR (*(volatile uint32_t *)0xE000E018u)
#define SYSTICK_RELOAD 0x00FFFFFFu

static volatile uint32_t ev_systick_wraps;

#define EV_MAX_ARGS 16
static char ev_cmdline[256];
static char *ev_argv[EV_MAX_ARGS + 1];

/* ARM semihosting call: operation in r0, parameter block in r1, result in r0. */
static int ev_semihost(int op, void *arg)
{
    register int r0 __asm__("r0") = op;
    register void *r1 __asm__("r1") = arg;
    __asm__ volatile("bkpt 0xAB" : "+r"(r0) : "r"(r1) : "memory");
    return r0;
}

static int ev_fetch_args(void)
{
    struct {
        char *buf;
        int len;
    } block;
    int argc = 0;
    char *p;
    block.buf = ev_cmdline;
    block.len = (int)sizeof(ev_cmdline) - 1;
    if (ev_semihost(0x15 /* SYS_GET_CMDLINE */, &block) != 0 || block.len <= 0) {
        return 0;
    }
    ev_cmdline[block.len] = '\0';
    p = ev_cmdline;
    while (*p != '\0' && argc < EV_MAX_ARGS) {
        while (*p == ' ') {
            *p++ = '\0';
        }
        if (*p == '\0') {
            break;
        }
        ev_argv[argc++] = p;
        while (*p != '\0' && *p != ' ') {
            ++p;
        }
    }
    ev_argv[argc] = 0;
    return argc;
}

void Reset_Handler(void)
{
    uint32_t *src = &__data_load__;
    uint32_t *dst;
    int argc;
    CPACR |= (0xFu << 20); /* CP10, CP11 full access: FPU and MVE */
    __asm__ volatile("dsb\n\tisb" ::: "memory");
    for (dst = &__data_start__; dst < &__data_end__;) {
        *dst++ = *src++;
    }
    for (dst = &__bss_start__; dst < &__bss_end__;) {
        *dst++ = 0u;
    }
    initialise_monitor_handles();
    argc = ev_fetch_args();
    exit(main(argc, ev_argv));
}

/* -nostartfiles drops crti/crtn; newlib's exit() still calls _fini. */
void _init(void);
void _fini(void);
void _init(void)
{
}
void _fini(void)
{
}

void Fault_Handler(void)
{
    _exit(99);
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
    do { /* reread if a wrap lands between the two reads */
        wraps = ev_systick_wraps;
        cvr = SYST_CVR;
    } while (wraps != ev_systick_wraps);
    return (uint64_t)wraps * (SYSTICK_RELOAD + 1u) + (SYSTICK_RELOAD - cvr);
}

uint32_t ev_board_tick_hz(void)
{
    return 32000000u;
}
