"""Simulated hardware: gait sources shared by the simulated STM32 and the simulated IMU."""
