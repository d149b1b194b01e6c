<?xml version="1.0"?>
<!--
  hexa10: a ~10 kg hexacopter as a JSBSim rigid body for swarm SITL.

  JSBSim integrates the 6-DOF body, gravity, ground contact, drag and wind. The rotors are not modelled
  by JSBSim: six body-frame forces (one per arm, r = 0.5 m, at 30 + 60*i degrees from the nose) and one
  yaw moment (rotor drag torque) are written from Python every step (sim_bridge/fdm.py), so the motor
  model, faults and control allocation stay in Python where the tests can see them.
  Units: the force magnitudes are in lbf, the moment in lbf*ft (JSBSim's internal units).
  Structural frame for locations: x aft, y right, z up; metres here.
-->
<fdm_config name="hexa10" version="2.0" release="BETA">
  <fileheader>
    <author>swarm-sitl</author>
    <description>10 kg hexacopter, arm 0.5 m, rotor forces from Python</description>
  </fileheader>

  <metrics>
    <!-- wingarea doubles as the frontal area for the drag model below -->
    <wingarea unit="M2">0.15</wingarea>
    <wingspan unit="M">1.2</wingspan>
    <chord unit="M">0.3</chord>
    <location name="AERORP" unit="M"><x>0</x><y>0</y><z>0</z></location>
    <location name="EYEPOINT" unit="M"><x>0</x><y>0</y><z>0</z></location>
    <location name="VRP" unit="M"><x>0</x><y>0</y><z>0</z></location>
  </metrics>

  <mass_balance>
    <ixx unit="KG*M2">0.25</ixx>
    <iyy unit="KG*M2">0.25</iyy>
    <izz unit="KG*M2">0.45</izz>
    <ixy unit="KG*M2">0</ixy>
    <ixz unit="KG*M2">0</ixz>
    <iyz unit="KG*M2">0</iyz>
    <emptywt unit="KG">10.0</emptywt>
    <location name="CG" unit="M"><x>0</x><y>0</y><z>0</z></location>
  </mass_balance>

  <!-- Four skid feet 0.3 m below the CG. BOGEY (not STRUCTURE) so gear/wow is set; the high rolling
       friction makes them behave as skids rather than wheels. 5000 N/m and 150 N*s/m per foot land a
       10 kg body without bounce (FACTS.md). -->
  <ground_reactions>
    <contact type="BOGEY" name="FOOT_FL">
      <location unit="M"><x>-0.3</x><y>-0.3</y><z>-0.3</z></location>
      <static_friction>0.8</static_friction>
      <dynamic_friction>0.5</dynamic_friction>
      <rolling_friction>0.5</rolling_friction>
      <spring_coeff unit="N/M">5000</spring_coeff>
      <damping_coeff unit="N/M/SEC">150</damping_coeff>
      <max_steer unit="DEG">0</max_steer>
      <brake_group>NONE</brake_group>
      <retractable>0</retractable>
    </contact>
    <contact type="BOGEY" name="FOOT_FR">
      <location unit="M"><x>-0.3</x><y>0.3</y><z>-0.3</z></location>
      <static_friction>0.8</static_friction>
      <dynamic_friction>0.5</dynamic_friction>
      <rolling_friction>0.5</rolling_friction>
      <spring_coeff unit="N/M">5000</spring_coeff>
      <damping_coeff unit="N/M/SEC">150</damping_coeff>
      <max_steer unit="DEG">0</max_steer>
      <brake_group>NONE</brake_group>
      <retractable>0</retractable>
    </contact>
    <contact type="BOGEY" name="FOOT_RL">
      <location unit="M"><x>0.3</x><y>-0.3</y><z>-0.3</z></location>
      <static_friction>0.8</static_friction>
      <dynamic_friction>0.5</dynamic_friction>
      <rolling_friction>0.5</rolling_friction>
      <spring_coeff unit="N/M">5000</spring_coeff>
      <damping_coeff unit="N/M/SEC">150</damping_coeff>
      <max_steer unit="DEG">0</max_steer>
      <brake_group>NONE</brake_group>
      <retractable>0</retractable>
    </contact>
    <contact type="BOGEY" name="FOOT_RR">
      <location unit="M"><x>0.3</x><y>0.3</y><z>-0.3</z></location>
      <static_friction>0.8</static_friction>
      <dynamic_friction>0.5</dynamic_friction>
      <rolling_friction>0.5</rolling_friction>
      <spring_coeff unit="N/M">5000</spring_coeff>
      <damping_coeff unit="N/M/SEC">150</damping_coeff>
      <max_steer unit="DEG">0</max_steer>
      <brake_group>NONE</brake_group>
      <retractable>0</retractable>
    </contact>
  </ground_reactions>

  <!-- Rotor i (1..6) sits at angle a = 30 + 60*(i-1) deg from the nose, clockwise seen from above:
       body x = 0.5 cos a (forward), body y = 0.5 sin a (right); structural x = -body x (aft).
       Thrust acts along body -z (up). -->
  <external_reactions>
    <force name="rotor1" frame="BODY">
      <location unit="M"><x>-0.4330127</x><y>0.25</y><z>0</z></location>
      <direction><x>0</x><y>0</y><z>-1</z></direction>
    </force>
    <force name="rotor2" frame="BODY">
      <location unit="M"><x>0</x><y>0.5</y><z>0</z></location>
      <direction><x>0</x><y>0</y><z>-1</z></direction>
    </force>
    <force name="rotor3" frame="BODY">
      <location unit="M"><x>0.4330127</x><y>0.25</y><z>0</z></location>
      <direction><x>0</x><y>0</y><z>-1</z></direction>
    </force>
    <force name="rotor4" frame="BODY">
      <location unit="M"><x>0.4330127</x><y>-0.25</y><z>0</z></location>
      <direction><x>0</x><y>0</y><z>-1</z></direction>
    </force>
    <force name="rotor5" frame="BODY">
      <location unit="M"><x>0</x><y>-0.5</y><z>0</z></location>
      <direction><x>0</x><y>0</y><z>-1</z></direction>
    </force>
    <force name="rotor6" frame="BODY">
      <location unit="M"><x>-0.4330127</x><y>-0.25</y><z>0</z></location>
      <direction><x>0</x><y>0</y><z>-1</z></direction>
    </force>
    <!-- Net rotor drag torque about body z (down): positive = yaw to the right. -->
    <moment name="yaw" frame="BODY">
      <direction><x>0</x><y>0</y><z>1</z></direction>
    </moment>
  </external_reactions>

  <propulsion/>

  <!-- Drag: a bluff body, CD 1.0 on 0.15 m^2 along the air-relative velocity (about 9 N at 10 m/s),
       plus small rotational damping from the rotors and frame. Wind enters through JSBSim's
       atmosphere/wind-*-fps properties, so the drag sees the air-relative velocity. -->
  <aerodynamics>
    <axis name="DRAG">
      <function name="aero/force/drag">
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <value>1.0</value>
        </product>
      </function>
    </axis>
    <axis name="ROLL">
      <function name="aero/moment/roll-damping">
        <!-- -0.05 N*m per rad/s, in lbf*ft -->
        <product>
          <property>velocities/p-aero-rad_sec</property>
          <value>-0.0369</value>
        </product>
      </function>
    </axis>
    <axis name="PITCH">
      <function name="aero/moment/pitch-damping">
        <product>
          <property>velocities/q-aero-rad_sec</property>
          <value>-0.0369</value>
        </product>
      </function>
    </axis>
    <axis name="YAW">
      <function name="aero/moment/yaw-damping">
        <!-- -0.15 N*m per rad/s: rotor inflow damping keeps yaw bounded when yaw control is lost -->
        <product>
          <property>velocities/r-aero-rad_sec</property>
          <value>-0.1106</value>
        </product>
      </function>
    </axis>
  </aerodynamics>
</fdm_config>
