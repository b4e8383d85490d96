"""Names of the supervisor's phases (Fig. 4) and of the reasons for its transitions."""

OFFBOARD = 0  # external control: commands from the ground station are applied
EMERGENCY_HOVER = 1  # onboard emergency controller, eqs (24), (26), (30), for 2 s
CRASH_LANDING = 2  # c = g - 1 m/s^2 for the time to descend from the last measured height
IDLE = 3  # motors off after the crash landing (or on the ground at power-on)
MOTORS_OFF = 4  # entry gate failed: all propellers off, ballistic fall
SOFT_LANDING = 5  # aided profile: hold a descent rate until touchdown is detected (vehicle.landing)

PHASES = ("offboard", "emergency_hover", "crash_landing", "idle", "motors_off", "soft_landing")

R_NONE = 0
R_CMD_TIMEOUT = 1
R_MOCAP_LOST = 2
R_HOVER_ELAPSED = 3
R_LANDING_ELAPSED = 4
R_GATE_UPDATE_AGE = 5
R_GATE_ANGLE = 6
R_GATE_SPEED = 7
R_CAUSE_CLEARED = 8
R_NOT_FLYING = 9
R_TOUCHDOWN = 10  # soft landing: impact, then no motion
R_LANDING_TIMEOUT = 11  # soft landing: no touchdown in time, motors cut as the paper's landing ends

REASONS = (
    "none",
    "command_timeout",
    "mocap_lost",
    "hover_elapsed",
    "landing_elapsed",
    "gate_update_age",
    "gate_angle",
    "gate_speed",
    "cause_cleared",
    "not_flying",
    "touchdown",
    "landing_timeout",
)
