"""Firmware in the loop: the real Crazyflie SITL firmware (``cf2``) flown by the simulator."""
