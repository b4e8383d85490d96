"""AscTec Hummingbird parameters, the paper's vehicle (Section II-A), with where each comes from.

[RotorPy] S. Folk et al., "RotorPy: A Python-based multirotor simulator with aerodynamics for
education and research", 2023, file rotorpy/vehicles/hummingbird_params.py (AscTec Hummingbird,
identified values).
[AscTec] AscTec Hummingbird specification: 8" propellers, ~0.5 kg take-off mass, thrust-to-weight
around 3-4.
[Paper] M. W. Mueller and R. D'Andrea, "Critical subsystem failure mitigation in an indoor UAV
testbed", 2012.
"""

from __future__ import annotations

G = 9.81  # m/s^2, eq (7)

MASS = 0.500  # kg, m_B [RotorPy]
ARM = 0.17  # m, l, rotor distance from the body centre [RotorPy d = 0.17]
I_XX = 3.65e-3  # kg m^2 [RotorPy]
I_YY = 3.68e-3  # kg m^2 [RotorPy]
I_ZZ = 7.03e-3  # kg m^2 [RotorPy]
KAPPA = 1.36e-7 / 5.57e-6  # m, eq (4): yaw moment per unit thrust, k_m / k_eta [RotorPy] = 0.0244
F_MAX = 4.5  # N per rotor: thrust-to-weight 3.7 [AscTec]
F_MIN = 0.05  # N per rotor: the motors idle, they do not stop, while flying

ROTOR_SPEED_HOVER = (MASS * G / 4 / 5.57e-6) ** 0.5  # rad/s, ~469 [RotorPy k_eta]
# Rotor drag, linear in airspeed: k_d * Omega per rotor, four rotors, per unit mass [RotorPy k_d].
# = 0.447 /s. Check against [Paper] Sec. V-C: ~10 deg pitch in steady flight at 4 m/s needs
# g tan(10 deg) / 4 m/s = 0.43 /s: the two independent sources agree within 4 %.
ROTOR_DRAG = 4 * 1.19e-4 * ROTOR_SPEED_HOVER / MASS  # 1/s
# Rotor drag is the blade-flapping tilt of each rotor's thrust vector (Hoffmann et al. 2007,
# "Quadrotor helicopter flight dynamics and control: theory and experiment", by the authors of
# the paper's ref [13]). The tilted thrust acts at the hub, so the same force also pitches the
# body away from its airspeed, with the lever HUB_HEIGHT: the rotor plane above the centre of
# mass. No identified value is published for the Hummingbird (RotorPy sets k_flap = 0); 5 cm is
# our estimate from its layout (propellers on top of the motors at the arm tips, the battery
# slung under the centre plate), uncertain by about +-2 cm. bench/fig5_sensitivity.py and
# docs/campaigns.md show what 0, 3, 5 and 7 cm do to Fig. 5.
HUB_HEIGHT = 0.05  # m
# Parasitic (frame) drag, quadratic: c_D / m [RotorPy c_Dx, c_Dz].
FRAME_DRAG_XY = 0.5e-2 / MASS  # 1/m
FRAME_DRAG_Z = 1e-2 / MASS  # 1/m
# Induced inflow: axial airspeed through the rotor disk changes its thrust,
# dT/T = -k_z Omega v_axial / T_hover [RotorPy k_z] = 0.089 per m/s. This is the paper's first
# explanation for the overshoot (Sec. V-C): braking tilts the rotors into the flow and they
# produce more thrust than commanded.
INFLOW_GAIN = 2.32e-4 * ROTOR_SPEED_HOVER / (MASS * G / 4)  # s/m
MOTOR_TAU = 0.005  # s, first-order motor response [RotorPy tau_m]

# Sensors
# ADXRS610-class MEMS rate gyro (the AscTec autopilot's): 0.05 deg/s/sqrt(Hz) noise density.
GYRO_NOISE_DENSITY = 0.05 * 3.141592653589793 / 180  # rad/s/sqrt(Hz)

# MPU-6000-class MEMS accelerometer [MPU-6000] (InvenSense PS-MPU-6000A-00 rev 3.4, Table 6.2:
# noise power spectral density 400 ug/sqrt(Hz); zero-g level change over -40..85 C: +-35 mg x, y).
# What a calibration at the flying temperature leaves: a few degrees of drift at ~0.3 mg/C plus the
# calibration's own error, ~2 mg = 0.02 m/s^2 per axis (1 sigma).
ACCEL_NOISE_DENSITY = 400e-6 * G  # m/s^2/sqrt(Hz), 3.9e-3
ACCEL_BIAS_RESIDUAL = 0.02  # m/s^2, 1 sigma per axis after calibration

# Onboard firmware defaults [Paper]
DT = 1.25e-3  # s, onboard loop period, Sec. IV-A
K_Q = 100.0  # 1/s, rate-loop gain, eq (26), Sec. IV-B
ZETA = 0.7  # damping ratio, Sec. IV-B
OMEGA_N = 2.0  # rad/s, natural frequency, Sec. IV-B
UPDATE_DELAY_STEPS = 21  # N, age of an offboard update, Sec. V-A (~27 ms)
EMERGENCY_HOVER_TIME = 2.0  # s, Sec. IV-C
CRASH_LANDING_ACCEL = 1.0  # m/s^2 downward, Sec. IV-C
GATE_MAX_UPDATE_AGE = 2.0  # s, Sec. IV-C
GATE_MAX_ANGLE = 1.0471975511965976  # rad (60 deg), Sec. IV-C
GATE_MAX_SPEED = 10.0  # m/s, Sec. IV-C
ANGLE_LIMIT = 1.0471975511965976  # rad (60 deg), limit applied to (24), Sec. IV-B
