"""Pi <-> STM32 wire protocol for the Movex hip exoskeleton (CAN and UART), with a simulated MCU."""
