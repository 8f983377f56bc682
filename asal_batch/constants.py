"""Every physical number of the laboratory, in one place.

Values are SI (metres, radians, kilograms, newtons) unless the name ends in
``_IN`` (inches) or ``_DEG`` (degrees). Each entry says where it comes from:

* ``paper §N``  -- the number is printed in section N of the defining paper,
  *Vision-guided strut installation* (NASA Langley, 1996).
* ``choice``    -- the paper is silent; the value is ours, chosen to be
  physically plausible for the 1996 ASAL hardware, and the reason is given.

Nothing else in the package may type a physical number: import it from here.
"""

from __future__ import annotations

import math

#: One inch in metres (exact).
INCH = 0.0254
#: One degree in radians.
DEG = math.pi / 180.0
#: Standard gravity [m/s^2]; the laboratory is 1 g (``gravity_scale = 1``).
G0 = 9.80665


def inches(x_m: float) -> float:
    """Convert metres to inches."""
    return x_m / INCH


# ---------------------------------------------------------------------------
# Truss geometry (paper §1.2; the strut length and layout are choices)
# ---------------------------------------------------------------------------
#: Strut length, node centre to node centre [m]. choice: other Langley reports
#: give 2 m struts for the 102-strut, 8 m truss.
STRUT_LENGTH = 2.0
#: Rings of the hexagonal top layer (19 nodes). choice: with 12 bottom nodes it
#: gives the paper's 102 struts.
TOP_RINGS = 2
#: Truss depth between top and bottom layer: regular tetrahedra, L*sqrt(2/3).
TRUSS_DEPTH = STRUT_LENGTH * math.sqrt(2.0 / 3.0)
#: Number of struts (paper §1.2) and nodes (choice, from the layout) of the planar truss.
N_STRUTS = 102
N_NODES = 31
#: Truss diameter across the hexagon's corners [m] (paper §1.2: 8 m).
TRUSS_SPAN = 8.0

# ---------------------------------------------------------------------------
# Node and receptacle hardware (paper §1.2, §3; positions along the strut are choices)
# ---------------------------------------------------------------------------
#: Node body radius [m]. choice: a compact machined node, small enough that the
#: targets of neighbouring receptacles do not touch it.
NODE_RADIUS = 0.040
#: Distance from node centre to the centre of a receptacle's vee groove [m].
#: choice: sets the end-effector length (``END_EFFECTOR_LENGTH``).
RECEPTACLE_GROOVE_OFFSET = 0.110
#: Distance from node centre to the receptacle's joint face (where the strut's
#: locking nut engages) [m]. choice.
RECEPTACLE_JOINT_OFFSET = 0.150
#: Receptacle diameter at the base of the vee groove [in] (paper §3).
RECEPTACLE_GROOVE_DIAMETER_IN = 0.75
#: Receptacle outer diameter beside the groove [in]. choice: a 0.25 in deep vee.
RECEPTACLE_OUTER_DIAMETER_IN = 1.25
#: Vee-groove width at its top, along the receptacle axis [in] (paper §3: the
#: groove gives a 0.5 in total, +/-0.25 in, Y capture zone).
VEE_GROOVE_WIDTH_IN = 0.5

# ---------------------------------------------------------------------------
# End-effector (paper §3, figs. 9 and 12)
# ---------------------------------------------------------------------------
#: Receptacle-finger tip-to-tip clearance along tool Z [in] (paper §3).
FINGER_TIP_CLEARANCE_IN = 1.75
#: X length of the finger capture zone (jaw length, palm to tip) [in] (paper §3).
FINGER_JAW_LENGTH_IN = 1.25
#: Gain of the effective capture zone from the chamfered finger tips, per side,
#: in X and in Z [in] (paper §3).
FINGER_CHAMFER_IN = 0.3
#: Finger blade thickness along Y where it enters the vee groove [in]. choice:
#: thinner than the groove so that the vee guides it.
FINGER_THICKNESS_IN = 0.2
#: Finger travel when closing, per finger [in]: from the open clearance down to
#: the groove diameter, (1.75 - 0.75) / 2 (derived from paper §3).
FINGER_STROKE_IN = (FINGER_TIP_CLEARANCE_IN - RECEPTACLE_GROOVE_DIAMETER_IN) / 2.0

#: Capture margins before contact, per side [in] (paper §3, derived above).
CAPTURE_MARGIN_X_CONTACT_IN = (FINGER_JAW_LENGTH_IN - RECEPTACLE_GROOVE_DIAMETER_IN) / 2.0
CAPTURE_MARGIN_Z_CONTACT_IN = (FINGER_TIP_CLEARANCE_IN - RECEPTACLE_GROOVE_DIAMETER_IN) / 2.0
#: The paper's capture zone, per side [in] (§3: +/-0.55 X, +/-0.25 Y, +/-0.8 Z): what
#: the simulator's contact physics is compared with and the scale of its capture
#: margin (``asal_batch.plants.capture_table``); the physics, not these, decides a capture.
CAPTURE_MARGIN_X_IN = CAPTURE_MARGIN_X_CONTACT_IN + FINGER_CHAMFER_IN
CAPTURE_MARGIN_Y_IN = VEE_GROOVE_WIDTH_IN / 2.0
CAPTURE_MARGIN_Z_IN = CAPTURE_MARGIN_Z_CONTACT_IN + FINGER_CHAMFER_IN

#: Distance between the two finger pairs' capture centres [m]: the nominal
#: receptacle separation of a 2 m strut (groove to groove).
END_EFFECTOR_LENGTH = STRUT_LENGTH - 2.0 * RECEPTACLE_GROOVE_OFFSET
#: Camera optical centre above the tool-frame centreline (+Z) [in]. Derived from
#: paper §5.1 and §8: the approach path is 3.8 in below the insertion plane and the
#: VAP puts the cameras 1.5 in from it, so 3.8 - 1.5 = 2.3 in.
CAMERA_HEIGHT_IN = 3.8 - 1.5
#: Camera optical centre behind the tool origin along X [in]. choice: equal to the
#: target face's offset in front of the receptacle axis, so that the camera-to-
#: target range equals the tool-to-goal distance the paper quotes (12 in to 5.75 in).
CAMERA_SETBACK_IN = 0.75
#: Lens focal lengths the cameras accept [mm] (paper §3); 12 mm is the default.
LENS_FOCAL_MM = {"12mm": 12.0, "6mm": 6.0}
DEFAULT_LENS = "12mm"
#: CCD sensor size [mm] and resolution [px]. choice: a 2/3-inch CCD (8.8 x 6.6 mm)
#: at 640 x 480, so that the 12 mm lens sees about 8.8 x 6.6 in (11 in diagonal) at
#: 12 in, the paper's "approximately 10 in about the expected receptacle" (§8).
CCD_WIDTH_MM = 8.8
CCD_HEIGHT_MM = 6.6
IMAGE_WIDTH_PX = 640
IMAGE_HEIGHT_PX = 480
#: Blooming of the CCD model the rendered frames go through (and that the
#: statistical model's bleeding law is derived from). choice: 20 px of bloom
#: reach per full well of excess charge, set from §7: with the CCD gain the
#: fixed 12-in light level leaves the dots unsaturated at 12 in, grows them by
#: a few pixels at 8-9 in and by ~20 px at 5.75 in, where the gap between the
#: key dot and its corner dot closes. The reach is 1.5 times longer along the
#: CCD columns (image y): charge flows along the vertical transfer channel more
#: easily than over the channel stops.
CCD_BLOOM_PX_PER_FULLWELL = 20.0
CCD_BLOOM_COLUMN_STRETCH = 1.5
#: Allowed ratio of a dot's equivalent diameter to the one the pattern's size
#: predicts, in the pose pipeline's dot test. choice: (0.5, 2.5); perspective
#: and thresholding shrink a dot, blooming grows it.
PIPELINE_DOT_SIZE_RANGE = (0.5, 2.5)
#: Lights per camera housing (paper §1.2).
LIGHTS_PER_HOUSING = 5
#: Radius of the ring of lights around the lens [in]. choice.
LIGHT_RING_RADIUS_IN = 0.6
#: Light intensity (MuJoCo diffuse) of one housing light at intensity 1.0, the
#: fixed level that suits 12 in (paper §7). choice, tuned for visible targets.
LIGHT_DIFFUSE_AT_UNIT_INTENSITY = 0.2
#: Spotlight cone half-angle [deg] and exponent of each housing light (it points
#: along the camera axis). choice: covers the 12 mm field.
LIGHT_CUTOFF_DEG = 35.0
LIGHT_EXPONENT = 2.0
#: Distance attenuation of a housing light, 1 / (a0 + a1 d + a2 d^2), d in m.
#: choice: close to the inverse square beyond a few inches, finite at the lamp.
LIGHT_ATTENUATION = (0.05, 0.0, 8.0)
#: Room light of the laboratory, seen from the camera (the render's headlight),
#: diffuse and ambient: it does not change with the housing lights. choice:
#: dim, about 5 % of the housing lights at 12 in.
ROOM_LIGHT_DIFFUSE = 0.05
ROOM_LIGHT_AMBIENT = 0.02

# ---------------------------------------------------------------------------
# End-effector body, wrist and collision proxies (choices; mjcf/end_effector.xml)
# ---------------------------------------------------------------------------
#: End-effector mass [kg], its inertia about the tool X (roll) and Z axes and about
#: the tool Y axis (along the beam) [kg m^2]. choice: a 20 kg beam 1.78 m long,
#: about m L^2 / 12 across it; the roll inertia is what the compliant wrist swings.
EE_MASS = 20.0
EE_ROLL_INERTIA = 5.4
EE_AXIAL_INERTIA = 0.05
#: Wrist roll stiffness of robot plus end-effector [N m/rad]. choice: a 20 N pull
#: on a receptacle 0.89 m from the centre rolls the wrist by about 0.5 deg, the
#: kind of twist the paper's §5.2 relieves with force-torque feedback.
EE_ROLL_STIFFNESS = 2000.0
#: Wrist force-torque sensor reference point behind the tool origin along -X [m]:
#: the wrist flange, 6 in behind the tool frame. choice.
WRIST_FT_SETBACK = 0.1524
#: Main beam between the finger pairs, a box in the tool frame [m]: its centre
#: along X, half length along Y and half height along Z (3 in deep along X, 2 in
#: high). choice.
EE_BEAM_CENTRE_X = -0.060325
EE_BEAM_HALF_LENGTH = 0.8826
EE_BEAM_HALF_HEIGHT = 0.0254
#: The beam's collision proxy: two capsules with the beam's half height as radius,
#: side by side along X at +/- this offset from its centre, which hug the 3 in deep
#: box within its rounded edges [m].
EE_BEAM_PROXY_OFFSET_X = 0.0127
#: Each camera housing's collision proxy [m]: one capsule along X between these two
#: X coordinates, at the camera's Y and height, with this radius (the housing is a
#: 1.5 x 2 x 1 in box centred 1.5 in behind the tool origin).
EE_HOUSING_PROXY_X = (-0.0508, -0.0254)
EE_HOUSING_PROXY_RADIUS = 0.0127

# ---------------------------------------------------------------------------
# Vision target (paper §1.2, fig. 10, fig. 23; the pattern is our design)
# ---------------------------------------------------------------------------
#: Target plate (aluminium backing with black mask rolled over it) [in]: width along
#: the receptacle axis, height along the insertion-plane normal. choice.
TARGET_PLATE_WIDTH_IN = 2.0
TARGET_PLATE_HEIGHT_IN = 2.0
TARGET_PLATE_THICKNESS_IN = 0.10
#: Target centre from the node centre along the receptacle axis [m]. choice: at
#: the receptacle's base (paper §1.2), inboard of the vee groove.
TARGET_CENTRE_OFFSET = 0.070
#: Target face in front of the receptacle axis, toward the robot (-X) [in]. choice:
#: in front of the receptacle's 1.25 in body (radius 0.625 in), so it never hides a dot.
TARGET_FACE_SETBACK_IN = 0.75
#: Retro-reflective dot diameter [in]. choice: 18 px across at 12 in with the
#: 12 mm lens, 38 px at 5.75 in.
TARGET_DOT_DIAMETER_IN = 0.25
#: Dot centres in target coordinates (u along the receptacle axis pointing from the
#: node into the strut, v = w x u with w the outward face normal) [in]. choice:
#: four corner dots of a 1.4 x 1.0 in rectangle and one "key" dot inside, near
#: the corner (+u, +v). The pattern has no rotational or mirror symmetry, so each
#: dot is identified, and a receptacle pointing the other way (the same part
#: turned 180 deg about its normal, as on the opposite side of a node) shows the
#: key dot in the opposite corner and is told apart.
TARGET_DOTS_IN = (
    (-0.70, -0.50),
    (0.70, -0.50),
    (0.70, 0.50),
    (-0.70, 0.50),
    (0.30, 0.22),
)

# ---------------------------------------------------------------------------
# Procedure geometry (paper §2, §5, §8)
# ---------------------------------------------------------------------------
#: Tool distance from the goal along -X at the vision approach point [in] (§2, §8).
VAP_RANGE_IN = 12.0
#: Approach path offset below the insertion plane (tool -Z) [in] (§5.1).
APPROACH_DEPTH_IN = 3.8
#: Tool distance from the goal at pose E [in] (§5.1).
POSE_E_RANGE_IN = 5.75
#: Joint mating tolerance [deg] (§4).
JOINT_MATING_TOLERANCE_DEG = 2.0
#: Target search (§7): roll steps, roll limit, yaw steps, yaw limit [deg].
SEARCH_ROLL_STEP_DEG = 1.0
SEARCH_ROLL_LIMIT_DEG = 3.0
SEARCH_YAW_STEP_DEG = 1.0
SEARCH_YAW_LIMIT_DEG = 3.0
#: Elevation of the approach direction out of the horizontal, toward the insertion
#: plane's normal side, per strut layer [deg]. choice: the paper fixes no rule. With
#: a horizontal approach the node's other receptacles (all mounted from the start)
#: lie between the camera and a face strut's target and hide its dots; tilting the
#: insertion plane about the strut clears the line of sight (checked on rendered
#: VAP images of all 102 installs, tests/test_render.py).
APPROACH_ELEVATION_DEG = {"top": 30.0, "bottom": -45.0, "core": 0.0}
#: Camera position along Y, outboard of each finger pair [m]: straight in front of
#: its target at the goal.
CAMERA_Y = END_EFFECTOR_LENGTH / 2.0 + (RECEPTACLE_GROOVE_OFFSET - TARGET_CENTRE_OFFSET)
#: Tolerance on |receptacle separation - end-effector length| for a two-receptacle
#: install to be "direct" (simultaneous capture) [in]. choice: centring the
#: end-effector between the receptacles then leaves each end at most 0.125 in off,
#: half the +/-0.25 in Y capture margin, the other half kept for pose error.
DIRECT_SEPARATION_TOLERANCE_IN = 0.25

# ---------------------------------------------------------------------------
# Controller and study-limit choices (paper §3, §6, §7, §9 name the behaviour only)
# ---------------------------------------------------------------------------
#: Range closed per image in the tracking approach (paper §9) [in]. choice: images
#: at video rate while the robot moves; 0.5 in keeps the approach's tick budget.
TRACKING_STEP_IN = 0.5
#: Extent of the cross-fire beam's "receptacle present" reading along the strut
#: axis (tool Y) [in]: the receptacle body blocks the beam while its groove centre
#: is within this distance of it. choice.
CROSSFIRE_REACH_Y_IN = 1.0
#: Tool ranges over which the camera-aiming pitch is tabulated for JAX [in].
#: choice: beyond pose E (5.75 in) and the largest VAP range (16 in) on both sides.
AIM_TABLE_RANGE_IN = (2.0, 20.0)
#: Estimator statistics of the approach (outcome columns, not decisions): a position
#: estimate is "within" at this per-axis error [in] (paper §3: the measured
#: translational accuracy, +/-0.25 in), an angle estimate "bad" beyond this error
#: [deg] (paper §3: about 5 deg of yaw and roll are expected), and identification
#: failures count as "near" below this range [in] (choice).
POSE_ACCURACY_IN = 0.25
ANGLE_ESTIMATE_BAD_DEG = 5.0
ID_FAIL_NEAR_RANGE_IN = 8.0
#: Largest gravity scale a study may set [g]. choice: the deflection model is linear
#: and its sag grows with the scale; beyond a few g the partly built truss would be
#: far outside the capture zones anyway (the deflection study sweeps 0 to 1.5 g).
GRAVITY_SCALE_MAX = 5.0
#: Allowed VAP ranges [in]. choice: from one incremental step beyond pose E (5.75 in)
#: to the range from which the tracking approach (0.5 in per image) plus a full
#: target search still fits the controller's tick budget
#: (``asal_batch.guidance.approach.APPROACH_TICKS``).
VAP_RANGE_LIMITS_IN = (7.75, 16.0)

# ---------------------------------------------------------------------------
# Structural properties for the gravity-deflection model (all choices)
# ---------------------------------------------------------------------------
#: Strut tube: graphite-epoxy, as in the Langley ASAL struts. choice: outer
#: diameter 1.0 in, wall 0.05 in, axial modulus 100 GPa, shear modulus 5 GPa.
STRUT_OUTER_DIAMETER = 1.0 * INCH
STRUT_WALL = 0.05 * INCH
STRUT_YOUNGS_MODULUS = 100.0e9
STRUT_SHEAR_MODULUS = 5.0e9
#: Strut mass including its two joint halves and locking nuts [kg]. choice.
STRUT_MASS = 1.4
#: Node mass without receptacles [kg]. choice.
NODE_MASS = 0.8
#: Mass of one receptacle with its target [kg]; every node carries all of its
#: receptacles from the start (they are part of the node). choice.
RECEPTACLE_MASS = 0.12
#: Mass of a receptacle's node with all its receptacles as the grasp-phase plant's
#: pivot mass, one value for every install [kg]: it sets the pivot hinges' inertia
#: (mass x arm^2), the slide's mass and, where a joint is soft enough to need no
#: armature, its damping. choice: just above the heaviest node of the truss
#: (``NODE_MASS`` + 9 ``RECEPTACLE_MASS`` = 1.88 kg); the deflection model and the
#: rendered scene use each node's own mass.
PIVOT_NODE_MASS = 2.0
#: Stiffness standing for a rigidly held receptacle (a base node) in the grasp
#: plant [N m/rad for the hinges, N/m for the slide]. choice: far stiffer than any
#: pivot the frame model gives.
RIGID_STIFFNESS = 1.0e6
#: Arm of the stiff pivot that stands for a rigidly held receptacle's support [m]:
#: the pivot sits this far behind the groove, along the receptacle axis. choice.
RIGID_PIVOT_ARM = 0.5
#: Placeholder for a receptacle with no far-side twin on its node: its target is put
#: this far along the install frame's Z, out of every camera's view [m]. choice.
ABSENT_TARGET_HEIGHT = 10.0


def strut_section() -> dict[str, float]:
    """Section properties of the strut tube.

    Returns:
        Dictionary with area ``A`` [m^2], second moment ``I`` [m^4] (same about
        both axes), polar moment ``J`` [m^4], and moduli ``E``, ``G`` [Pa].
    """
    ro = STRUT_OUTER_DIAMETER / 2.0
    ri = ro - STRUT_WALL
    area = math.pi * (ro**2 - ri**2)
    second = math.pi / 4.0 * (ro**4 - ri**4)
    return {
        "A": area,
        "I": second,
        "J": 2.0 * second,
        "E": STRUT_YOUNGS_MODULUS,
        "G": STRUT_SHEAR_MODULUS,
    }


def focal_px(lens: str = DEFAULT_LENS) -> float:
    """Focal length of a lens in pixels of the chosen CCD.

    Args:
        lens: Lens key, ``"12mm"`` or ``"6mm"``.

    Returns:
        Focal length in pixels (square pixels: 8.8 mm / 640 = 6.6 mm / 480).

    Raises:
        ValueError: For an unknown lens.
    """
    if lens not in LENS_FOCAL_MM:
        raise ValueError(f"unknown lens {lens!r}; allowed: {sorted(LENS_FOCAL_MM)}")
    return LENS_FOCAL_MM[lens] * IMAGE_WIDTH_PX / CCD_WIDTH_MM


def fovy_deg(lens: str = DEFAULT_LENS) -> float:
    """Vertical field of view of a lens on the chosen CCD (MuJoCo's ``fovy``)."""
    if lens not in LENS_FOCAL_MM:
        raise ValueError(f"unknown lens {lens!r}; allowed: {sorted(LENS_FOCAL_MM)}")
    return 2.0 * math.degrees(math.atan(CCD_HEIGHT_MM / 2.0 / LENS_FOCAL_MM[lens]))


#: Vee groove widths [in] that ``analysis/paper_claims.py`` runs besides the paper's
#: (0.5 in, a +/-0.25 in Y zone, §3). choice: from the narrowest the 0.2 in finger
#: blade fits (a +/-0.11 in zone, where captures start to miss) to 1.4 times it.
PAPER_CLAIMS_VEE_GROOVES_IN = (0.22, 0.3, 0.4, 0.5, 0.7)


# ---------------------------------------------------------------------------
# The operator's human errors (paper §6, §7 name the interventions, never their accuracy)
# ---------------------------------------------------------------------------
#: Error of the operator's graphic overlay placed on the digitised image (paper §6:
#: "the operator positions a graphical target overlay over a digitized target
#: image"), standard deviation per image axis of the overlay's centre and of its
#: size measured at the pattern's edge [px]. choice: a trained operator sets the
#: overlay to about a tenth of a 0.25 in dot's image (18 px across at 12 in, 38 px
#: at 5.75 in with the 12 mm lens).
OPERATOR_OVERLAY_PX = 2.0
#: Residual error of the fingers after the operator's manual repositioning (paper §6:
#: "the system requests manual assistance to reposition the receptacle fingers"),
#: per tool axis [in]. choice: the operator jogs the fingers watching the video and
#: the cross-fire bit, to about a tenth of an inch; the capture zone then decides.
OPERATOR_ASSIST_RESIDUAL_IN = 0.1
#: Mean wait before the operator attends to a request (paper §6: the system
#: "requests" confirmation or assistance) [s], drawn per request from an exponential
#: (human response times are right-skewed). choice: an operator at the console
#: watching the assembly; the handling itself is ``operator_time``.
OPERATOR_RESPONSE_S = 10.0

# ---------------------------------------------------------------------------
# Robot absolute error that does not cancel (paper §1.1 "robot inaccuracies", §8)
# ---------------------------------------------------------------------------
#: Amplitude of the smooth part of the arm's absolute positioning error, standard
#: deviation per axis at any point of the workspace [in]. choice: an uncalibrated
#: 1990s six-axis arm is accurate to a few millimetres; 0.1 in (2.5 mm) varies over
#: the workspace on top of the rigid 0.25 in offset (``robot_bias_sigma``).
ROBOT_FIELD_SIGMA_IN = 0.1
#: Correlation length of that error over the workspace [in] (Gaussian covariance
#: exp(-d^2 / (2 L^2))). choice: joint-angle and link errors change the tool error
#: over a third of the 60 in reach (paper §1.1).
ROBOT_FIELD_LENGTH_IN = 20.0
#: Random Fourier features of the error field drawn per episode. choice: 16 cosines
#: give a smooth field with the stated covariance at negligible cost.
ROBOT_FIELD_FEATURES = 16

# ---------------------------------------------------------------------------
# Lamps that fail and masks knocked loose (paper §6, §7)
# ---------------------------------------------------------------------------
#: Largest mean size of a laminated mask's misalignment [in]. choice: half the
#: 2 in backing plate (``TARGET_PLATE_WIDTH_IN``); a mask moved farther is no longer on its target.
MASK_MISALIGN_MAX_IN = 1.0
#: Mean size of a laminated mask's misalignment by incidental contact [in] (paper
#: §7: "an occasional target mask would be misaligned"; the paper gives no size).
#: choice: 0.25 in, the paper's measured translation accuracy and the Y (vee-groove)
#: capture margin: large against every other target error (dots 0.01 in), so a
#: misaligned mask alone can spend the Y margin.
MASK_MISALIGN_IN = 0.25
#: Relative spread of that size: uniform in ``[1 - s, 1 + s]`` times the mean, in a
#: direction uniform in the target plane. choice: 0.5, contact knocks a mask by
#: different amounts (0.125-0.375 in at the default mean), some harmless, some not.
MASK_MISALIGN_SPREAD = 0.5
#: Probability that a laminated target's mask is misaligned in an episode. choice:
#: 0.05, "occasional" (paper §7): about one install in ten with two targets has one.
MASK_MISALIGN_PROB = 0.05

# ---------------------------------------------------------------------------
# Receptacle capture by contact physics (paper §3, fig. 9; asal_batch.plants.capture)
# ---------------------------------------------------------------------------
#: Leg of the 45 deg chamfers on each finger prong's tip [in]. choice: the paper's
#: +/-0.3 in gain (``FINGER_CHAMFER_IN``) is the chamfer plus the arc of the round
#: groove base that a tip can still slide on before friction holds it,
#: r (1 - sin(atan mu)) = 0.21 in at mu = 0.5; a 0.1 in chamfer makes up the rest,
#: and the contact physics then measures +/-0.55 X and +/-0.725 Z against the
#: paper's 0.55 and 0.8 (C engine, ``asal-batch capture-zone``; MJX 0.55 and 0.75).
CAPTURE_CHAMFER_LEG_IN = 0.1
#: Coulomb friction between finger and receptacle. choice: 0.5, dry anodised
#: aluminium on steel; with it the tips slide on the groove's circular cross
#: section (paper §3) until the contact normal is within 27 deg of the closing force.
CAPTURE_FINGER_FRICTION = 0.5
#: Translational stiffness of the receptacle's mount along each tool axis [N/m].
#: choice: 1e4, between the frame model's cantilevered receptacles (about 1e3 N/m
#: at the groove, hinge stiffness / arm^2) and its supported nodes (1e5-1e6 N/m),
#: in series with the wrist's compliance that lets a stiff node be pushed at all.
CAPTURE_MOUNT_STIFFNESS = 1.0e4
#: Closing force limit of each finger [N]. choice: 300 N, enough to push a 1e4 N/m
#: mount the 0.3 in a chamfer asks through a 45 deg face at mu = 0.5.
CAPTURE_FINGER_FORCE = 300.0
#: Largest chamfer leg a study may ask for [in]. choice: 0.4 in, the depth of the
#: prong's straight inner wall (``asal_batch.plants.capture.PRONG_WALL_IN``) it is cut into.
CAPTURE_CHAMFER_MAX_IN = 0.4
