<?xml version="1.0"?>
<!--
  Project quadrotor, F450 class (1.4 kg, 450 mm diagonal, X layout).
  Thrust is four body-frame point forces at the rotor hubs plus one yaw moment;
  the autopilot's mixer sets them (lbf and lbf*ft) through
  external_reactions/rotorN/magnitude and external_reactions/yaw/magnitude.
  Structural frame: x aft, y right, z up. Body frame: x forward, y right, z down.
  Rotor order (ArduCopter X): 1 front-right, 2 aft-left, 3 front-left, 4 aft-right.
  No engines, gear or aerodynamic coefficients: ground and deck contact are handled
  by the Python adapter, a small linear drag is applied by it as well.
-->
<fdm_config name="quad_f450" version="2.0" release="BETA">
  <fileheader>
    <author>rdv-dmpc</author>
    <description>F450-class quadrotor driven by external rotor forces</description>
  </fileheader>
  <metrics>
    <wingarea unit="M2">0.05</wingarea>
    <wingspan unit="M">0.45</wingspan>
    <chord unit="M">0.1</chord>
    <location name="AERORP" unit="M"><x>0</x><y>0</y><z>0</z></location>
    <location name="EYEPOINT" unit="M"><x>0</x><y>0</y><z>0</z></location>
    <location name="VRP" unit="M"><x>0</x><y>0</y><z>0</z></location>
  </metrics>
  <mass_balance>
    <ixx unit="KG*M2">0.0190</ixx>
    <iyy unit="KG*M2">0.0190</iyy>
    <izz unit="KG*M2">0.0252</izz>
    <ixy unit="KG*M2">0</ixy>
    <ixz unit="KG*M2">0</ixz>
    <iyz unit="KG*M2">0</iyz>
    <emptywt unit="KG">1.4</emptywt>
    <location name="CG" unit="M"><x>0</x><y>0</y><z>0</z></location>
  </mass_balance>
  <ground_reactions/>
  <propulsion/>
  <external_reactions>

    <force name="rotor1" frame="BODY" unit="LBS">
      <location unit="M">
        <x>-0.1590</x>
        <y>0.1590</y>
        <z>0.0</z>
      </location>
      <direction>
        <x>0</x>
        <y>0</y>
        <z>-1</z>
      </direction>
    </force>

    <force name="rotor2" frame="BODY" unit="LBS">
      <location unit="M">
        <x>0.1590</x>
        <y>-0.1590</y>
        <z>0.0</z>
      </location>
      <direction>
        <x>0</x>
        <y>0</y>
        <z>-1</z>
      </direction>
    </force>

    <force name="rotor3" frame="BODY" unit="LBS">
      <location unit="M">
        <x>-0.1590</x>
        <y>-0.1590</y>
        <z>0.0</z>
      </location>
      <direction>
        <x>0</x>
        <y>0</y>
        <z>-1</z>
      </direction>
    </force>

    <force name="rotor4" frame="BODY" unit="LBS">
      <location unit="M">
        <x>0.1590</x>
        <y>0.1590</y>
        <z>0.0</z>
      </location>
      <direction>
        <x>0</x>
        <y>0</y>
        <z>-1</z>
      </direction>
    </force>

    <force name="drag" frame="LOCAL" unit="LBS">
      <location unit="M"><x>0</x><y>0</y><z>0</z></location>
      <direction><x>1</x><y>0</y><z>0</z></direction>
    </force>
    <moment name="yaw" frame="BODY" unit="LBSFT">
      <direction>
        <x>0</x>
        <y>0</y>
        <z>-1</z>
      </direction>
    </moment>
  </external_reactions>
  <aerodynamics>
    <axis name="DRAG"/>
    <axis name="SIDE"/>
    <axis name="LIFT"/>
    <axis name="ROLL"/>
    <axis name="PITCH"/>
    <axis name="YAW"/>
  </aerodynamics>
</fdm_config>
