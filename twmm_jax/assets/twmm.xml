<!--
  Two-wheels driven mobile manipulator of Nozaki & Murakami (2009), Table III.
  The single source of every physical number of the robot: Python reads them off the loaded model.

  Frames: the base body's origin is the wheel-axle midpoint (the origin of Sigma_R), x along the
  heading, z up. Pitch joints turn about +y, so a positive pitch tips a link's +x end downwards
  and the body's top forwards; at q = 0 every arm link points along +x (horizontal), so the
  3rd link's posture theta_3rd = q0 + q2 + q3 + q4 is 0 when it is horizontal (eq. 24).

  Choices the paper does not make (each documented here, the numbers below):
  - tread W = 0.40 m (wheel hinges at y = +-W/2);
  - wheels collide as spheres of radius R: one smooth contact each (plane-cylinder contacts jump
    at ~0.05 rad of tilt in MJX); their inertia is a thin disc's (axial 0.5 m R^2, diametral
    0.25 m R^2); the cylinders drawn are visual only;
  - links are capsules of radius 0.03 m whose mass gives their inertia; link 0 is a box;
  - joint 5 (wrist yaw) turns about -z so that the handled point's direction in Sigma_R is
    q1 - q5, as in eqs. (29)-(32); joint 6 is a roll about link 5's axis (the object's posture);
  - q5 and q6 are passive, with damping 0.05 N m s/rad (a small bearing friction);
  - arm motors: +-60 N m (shoulder), +-40 N m (elbow), +-20 N m (wrist); wheel motors +-40 N m;
    floor-wheel friction mu = 1 (rubber on a floor). The paper states no limit and assumes rolling
    without slip: robot.load(variant="ideal") removes every torque limit and raises the friction
    to the custom number ideal_friction below (the only place that number lives);
  - timestep 1 ms, Euler; Newton solver with iterations=1 and a fixed short line search, so that
    reverse-mode gradients pass through mjx.step (see DESIGN.md);
  - only the two wheels touch the floor (explicit contact pairs; all geoms have contype 0);
  - the body "hand" is the human's hand, a point mass at the end-effector set by the human model.
-->
<mujoco model="twmm">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="Euler" solver="Newton" iterations="1" ls_iterations="4"
          gravity="0 0 -9.8"/>

  <default>
    <geom contype="0" conaffinity="0" rgba="0.7 0.7 0.75 1"/>
    <joint damping="0"/>
    <motor ctrllimited="true"/>
    <default class="arm_link">
      <geom type="capsule" size="0.03" rgba="0.35 0.5 0.8 1"/>
    </default>
  </default>

  <custom>
    <!-- the floor-wheel friction of the "ideal" variant (robot.VARIANTS): no slip in practice -->
    <numeric name="ideal_friction" data="100"/>
  </custom>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.9 0.9 0.9" rgb2="0.8 0.8 0.8" width="512" height="512"/>
    <material name="grid" texture="grid" texrepeat="8 8"/>
  </asset>

  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="0 0 0.1" material="grid" friction="1.0 0.005 0.0001"/>

    <!-- link 0: the platform body, l0 = 0.20 m, m0 = 5.2 kg; origin at the axle midpoint, R above the floor -->
    <body name="link0" pos="0 0 0.2">
      <freejoint name="root"/>
      <!-- its mass sits high (batteries and electronics near the top): COM 0.15 m above the axle -->
      <inertial pos="0 0 0.15" mass="5.2" diaginertia="0.0563 0.0284 0.0501"/>
      <geom name="link0" type="box" pos="0 0 0.1" size="0.08 0.12 0.1" mass="0"/>

      <!-- wheels: R = 0.20 m, 4.2 kg each, at +-W/2 with W = 0.40 m; right wheel on -y -->
      <body name="wheel_r" pos="0 -0.2 0">
        <joint name="wheel_r" type="hinge" axis="0 1 0"/>
        <inertial pos="0 0 0" mass="4.2" diaginertia="0.042 0.084 0.042"/>
        <geom name="wheel_r" type="sphere" size="0.2" group="3" friction="1.0 0.005 0.0001"/>
        <geom name="wheel_r_visual" type="cylinder" size="0.2 0.02" euler="1.5707963 0 0" mass="0" rgba="0.2 0.2 0.2 1"/>
      </body>
      <body name="wheel_l" pos="0 0.2 0">
        <joint name="wheel_l" type="hinge" axis="0 1 0"/>
        <inertial pos="0 0 0" mass="4.2" diaginertia="0.042 0.084 0.042"/>
        <geom name="wheel_l" type="sphere" size="0.2" group="3" friction="1.0 0.005 0.0001"/>
        <geom name="wheel_l_visual" type="cylinder" size="0.2 0.02" euler="1.5707963 0 0" mass="0" rgba="0.2 0.2 0.2 1"/>
      </body>

      <!-- link 1 (l1 = 0.30 m, 1.35 kg): shoulder yaw q1, then shoulder pitch q2, on top of link 0 -->
      <body name="link1" pos="0 0 0.2">
        <joint name="q1" type="hinge" axis="0 0 1"/>
        <joint name="q2" type="hinge" axis="0 1 0"/>
        <geom name="link1" class="arm_link" fromto="0 0 0 0.3 0 0" mass="1.35"/>
        <!-- link 2 (l2 = 0.30 m, 1.35 kg): elbow pitch q3 -->
        <body name="link2" pos="0.3 0 0">
          <joint name="q3" type="hinge" axis="0 1 0"/>
          <geom name="link2" class="arm_link" fromto="0 0 0 0.3 0 0" mass="1.35"/>
          <!-- link 3 (l3 = 0.10 m, 0.5 kg): wrist pitch q4; its tip is the control point x_3rd -->
          <body name="link3" pos="0.3 0 0">
            <joint name="q4" type="hinge" axis="0 1 0"/>
            <geom name="link3" class="arm_link" fromto="0 0 0 0.1 0 0" mass="0.5"/>
            <site name="control_point" pos="0.1 0 0" size="0.015" rgba="1 0.2 0.2 1"/>
            <!-- link 4 (l4 = 0.10 m, 0.5 kg): passive wrist yaw q5, an encoder of the object's direction -->
            <body name="link4" pos="0.1 0 0">
              <joint name="q5" type="hinge" axis="0 0 -1" damping="0.05"/>
              <geom name="link4" class="arm_link" fromto="0 0 0 0.1 0 0" mass="0.5" rgba="0.8 0.6 0.3 1"/>
              <!-- link 5 (l5 = 0.10 m, 0.5 kg): passive q6, an encoder of the object's posture -->
              <body name="link5" pos="0.1 0 0">
                <joint name="q6" type="hinge" axis="1 0 0" damping="0.05"/>
                <geom name="link5" class="arm_link" fromto="0 0 0 0.1 0 0" mass="0.5" rgba="0.8 0.6 0.3 1"/>
                <site name="end_effector" pos="0.1 0 0" size="0.02" rgba="0.2 1 0.2 1"/>
                <!-- markers of the object's posture for the human model (its roll about link 5's
                     axis): joint 6 on the axis, and a point above the axis; no mass, no physics -->
                <site name="wrist_roll" pos="0 0 0" size="0.005" group="4"/>
                <site name="object_top" pos="0.1 0 0.05" size="0.005" group="4"/>
                <!-- the human's hand on the handled object: a point mass at the end-effector whose
                     mass the human model sets per scenario (its M of eq. 39); not part of the robot -->
                <body name="hand" pos="0.1 0 0">
                  <inertial pos="0 0 0" mass="1e-6" diaginertia="1e-9 1e-9 1e-9"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <pair name="floor_wheel_r" geom1="floor" geom2="wheel_r" condim="3" friction="1.0 1.0 0.005 0.0001 0.0001"/>
    <pair name="floor_wheel_l" geom1="floor" geom2="wheel_l" condim="3" friction="1.0 1.0 0.005 0.0001 0.0001"/>
  </contact>

  <actuator>
    <motor name="wheel_r" joint="wheel_r" ctrlrange="-40 40"/>
    <motor name="wheel_l" joint="wheel_l" ctrlrange="-40 40"/>
    <motor name="q1" joint="q1" ctrlrange="-60 60"/>
    <motor name="q2" joint="q2" ctrlrange="-60 60"/>
    <motor name="q3" joint="q3" ctrlrange="-40 40"/>
    <motor name="q4" joint="q4" ctrlrange="-20 20"/>
  </actuator>

  <keyframe>
    <!-- rest posture of the arm relative to the body: link 1 along the body, link 2 bent 107 deg,
         the object along the arm's line (q5 = 0). That is an equilibrium of the configuration
         control (eq. 34: dV/dq5 = 0), which acts from t = 0 with k = -1; a start off it turns the
         platform during the rest. robot.rest_qpos finds the body's balancing pitch and sets q4 so
         that the 3rd link is horizontal (theta_3rd = 0, eq. 24): those two are not written here -->
    <key name="rest" qpos="0 0 0.2  1 0 0 0  0 0  0 -1.5707963 1.8707963 0 0 0"/>
  </keyframe>
</mujoco>
