<?xml version="1.0"?>
<!-- fcswarm's MAVLink 2 dialect: what common.xml lacks for distributed formation-containment control.
     Ids 61400-61409 lie in the unallocated private range 60100-65535 (docs/wire.md §3.2).
     All positions, velocities and accelerations are in the local NED frame (converted at the codec). -->
<mavlink>
  <include>common_subset.xml</include>
  <version>3</version>
  <dialect>61</dialect>
  <enums>
    <enum name="FCSWARM_PLANNER_MODE">
      <description>Mode of the motion planner (Algorithms 1 and 2).</description>
      <entry value="0" name="FCSWARM_MODE_CONSTANT"><description>Constant-velocity virtual leader.</description></entry>
      <entry value="1" name="FCSWARM_MODE_SEEK"><description>Goal seeking, eq. (32).</description></entry>
      <entry value="2" name="FCSWARM_MODE_AVOID"><description>Repulsive field, eq. (35).</description></entry>
      <entry value="3" name="FCSWARM_MODE_ESCAPE"><description>Rotated field, eq. (38).</description></entry>
      <entry value="4" name="FCSWARM_MODE_CHOKE_STOP"><description>Choke point: stopping.</description></entry>
      <entry value="5" name="FCSWARM_MODE_SHRINK"><description>Choke point: shrinking s.</description></entry>
      <entry value="6" name="FCSWARM_MODE_PASS"><description>Choke point: passing.</description></entry>
      <entry value="7" name="FCSWARM_MODE_RESTORE"><description>Restoring s.</description></entry>
      <entry value="8" name="FCSWARM_MODE_ARRIVED"><description>At the goal.</description></entry>
      <entry value="9" name="FCSWARM_MODE_HOLD"><description>No route to the goal: holding.</description></entry>
    </enum>
  </enums>
  <messages>
    <message id="61400" name="FCSWARM_TICK">
      <description>Lockstep clock: the world publishes tick k with its simulated time.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulated mission time of this tick.</field>
      <field type="uint32_t" name="tick">Tick index k.</field>
    </message>
    <message id="61401" name="FCSWARM_SCALE">
      <description>The planner's scaling vector s of eq. (39) and its rate, valid from tick `tick`.</description>
      <field type="uint64_t" name="time_usec" units="us">Mission time.</field>
      <field type="uint32_t" name="tick">Tick index.</field>
      <field type="float[3]" name="scale">s = [s_x, s_y, s_z] (NED axes order x, y, z of the ENU frame swapped).</field>
      <field type="float[3]" name="scale_rate" units="1/s">ds/dt.</field>
      <field type="uint8_t" name="mode" enum="FCSWARM_PLANNER_MODE">Planner mode.</field>
    </message>
    <message id="61402" name="FCSWARM_LEADER_REPORT">
      <description>A leader's report to the planner: its position, its beam readings and its formation error.</description>
      <field type="uint64_t" name="time_usec" units="us">Mission time of the readings.</field>
      <field type="uint32_t" name="tick">Tick index.</field>
      <field type="float[3]" name="position" units="m">Leader position (NED).</field>
      <field type="float[6]" name="ranges" units="m">Beams front, back, left, right, up, down; NaN: nothing in range or no beam.</field>
      <field type="float" name="formation_error" units="m">Norm of the leader's formation error xi_i, eq. (3).</field>
      <field type="uint8_t" name="flags">Bit 0: the ranges are a new sensor sample (otherwise ignore them).</field>
    </message>
    <message id="61403" name="FCSWARM_NEARBY">
      <description>A body server's relative sensor: the agents within sensing range of one agent's body, at their own positioning systems' estimates; up to 8 per frame, `count` in all at this tick (a tick with nobody near sends one frame with count 0).</description>
      <field type="uint64_t" name="time_usec" units="us">Mission time of the estimates.</field>
      <field type="uint32_t" name="tick">Tick index.</field>
      <field type="uint8_t" name="count">How many agents are near at this tick, over all its frames.</field>
      <field type="uint8_t" name="first">Index, among the count, of this frame's first agent.</field>
      <field type="uint8_t[8]" name="ids">MAVLink system ids of this frame's agents; 0: unused slot.</field>
      <field type="float[24]" name="positions" units="m">Their positions (NED), three per agent.</field>
      <field type="float[24]" name="velocities" units="m/s">Their velocities (NED), three per agent.</field>
    </message>
  </messages>
</mavlink>
