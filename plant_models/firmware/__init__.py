"""Emulated STM32 firmware: one sans-IO model per board."""
