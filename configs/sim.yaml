# Simulator parameters (sim.SimConfig). Every key is documented on the dataclass; these are its defaults.
# Load with sim.load_config('configs/sim.yaml'); an unknown key or a wrong type is an error naming the key.
# timing (paper Sec. IV-A: everything recorded at 60 Hz)
physics_hz: 240  # PyBullet's default step; stable for the contact stiffness used here
control_hz: 60  # control, tactile and image rate of the paper
solver_iterations: 50  # PyBullet default; at 30 the peg jams on the chamfer and grasps creep more
# arm
joint_speed_limit: 3.141592653589793  # rad/s, UR7e datasheet: 180 deg/s on every joint
joint_torques: [150.0, 150.0, 150.0, 28.0, 28.0, 28.0]  # N m, UR5e/UR7e joint sizes
# gripper (Robotiq 2F-85-like)
stroke: 0.085  # m, 2F-85 full opening
grip_stiffness: 1000.0  # N/m per finger: 1 N per pad for each mm the target lies past contact
grip_force_cap: 30.0  # N per pad; well below the 2F-85's 235 N, enough for every task here
finger_speed: 0.05  # m/s per finger (100 mm/s closing), within the 2F-85's 20-150 mm/s
finger_friction: 1.0  # rubber pad on plastic/metal
# tactile pads (TSF-85-like)
pad_size: [0.022, 0.0375]  # m, (across, along) the finger
taxel_full_scale: 2.0  # N per taxel at reading 1.0: a 30 N grasp over ~15 taxels stays unsaturated
tactile_proximity: 0.001  # m; surfaces this close to the pad count as touching (soft skin)
tactile_noise: 0.0  # std of additive Gaussian noise on each reading (normalized units)
# cameras
camera_fov: 60.0  # deg, vertical field of view of both cameras (D455-like narrow crop)
external_eye: [0.80, -0.25, 0.40]  # m, external camera position, 0.55 m from the work area
external_target: [0.49, 0.02, 0.04]  # m, the point it looks at
low_light_gain: 0.3  # image scale in the low_light condition
low_light_noise: 6.0  # grey levels, Gaussian noise in the low_light condition
# object and start poses
pose_scale: 1.0  # scales every per-episode pose offset (objects +-2-4 cm, start +-1-2 cm at 1); 0 fixes them
# peg
peg_offset_range: [0.0015, 0.004]  # m, |hidden hole offset|: > clearance, < chamfer
peg_clearance: 0.0005  # m per side; tight fit, so a visible-pose insertion jams
peg_chamfer: 0.005  # m, 45 deg chamfer width; catches the peg for every hidden offset
peg_depth: 0.015  # m of insertion counted as success
# chip
chip_mass_range: [0.02, 0.32]  # kg, log-uniform: 16x range of needed grip
chip_mass_nominal: 0.08  # kg assumed without touch: geometric mean of the range
chip_break_ratio: [2.0, 3.0]  # breaking force / force needed to hold
chip_friction: 0.5  # chip-pad friction; Coulomb grip per pad = m g / (2 mu)
chip_creep_factor: 1.5  # holding force / Coulomb bound, measured for Bullet's creeping friction
# cap
cap_turns_range: [0.5, 1.25]  # turns until the thread releases
cap_turns_nominal: 0.75  # what a controller without touch assumes: a common 3/4-turn thread
cap_pitch: 0.002  # m per turn (bottle thread)
cap_friction_torque: 0.05  # N m of thread friction, well inside the grasp's torque capacity
# wipe
wipe_stiffness_range: [250.0, 4000.0]  # N/m, log-uniform board mount stiffness
wipe_stiffness_nominal: 1000.0  # N/m assumed without touch: geometric mean of the range
wipe_force_band: [2.5, 6.0]  # N, press force that wipes without damage
wipe_fraction: 0.8  # of the 10 marks, for success
# step limits (60 Hz): a few seconds each, paper-like short episodes
max_steps: {cap: 600, chip: 600, peg: 360, wipe: 540}
