/* Minimal Cortex-M4F start-up for bare-metal runs on QEMU mps2-an386 with semihosting
 * (used by the workbench codegen tests and benchmark; not part of the generated loop).
 * Enables the FPU, clears .bss, opens the semihosting console, runs main, exits. */
#include <stdint.h>
#include <stdlib.h>

extern uint32_t __stack_top;
extern uint32_t __bss_start__;
extern uint32_t __bss_end__;
extern int main(void);
extern void initialise_monitor_handles(void);

void Reset_Handler(void);
void Default_Handler(void);
void _init(void);
void _fini(void);

/* newlib's exit() runs __libc_fini_array, which calls _fini; nothing to finalise here */
void _init(void) {}
void _fini(void) {}

void Default_Handler(void) {
  exit(99);
}

void Reset_Handler(void) {
  uint32_t* p;
  /* CPACR: full access to CP10 and CP11 before the first float instruction */
  *(volatile uint32_t*)0xE000ED88u |= (0xFu << 20);
  __asm volatile("dsb\n\tisb");
  for (p = &__bss_start__; p < &__bss_end__; ++p) *p = 0;
  initialise_monitor_handles();
  exit(main());
}

typedef void (*m4_vector_t)(void);
__attribute__((section(".isr_vector"), used)) const m4_vector_t m4_vectors[16] = {
  (m4_vector_t)(uintptr_t)&__stack_top, Reset_Handler, Default_Handler, Default_Handler,
  Default_Handler, Default_Handler, Default_Handler, 0, 0, 0, 0,
  Default_Handler, Default_Handler, 0, Default_Handler, Default_Handler,
};
