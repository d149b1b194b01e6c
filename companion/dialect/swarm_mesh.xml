<?xml version="1.0"?>
<!-- Swarm mesh dialect of the companion (Swarm Coordination Module). Owned by companion/.
     Message ids 60110..60119 (above the 60053 allocated by common.xml and the 60100 floor of this project).
     Positions are in the swarm frame: local NED metres from the scenario's geodetic origin. -->
<mavlink>
  <include>common.xml</include>
  <version>1</version>
  <dialect>60110</dialect>
  <enums>
    <enum name="SWARM_SIGMA">
      <description>Functional state of one health-vector component (paper Table IV).</description>
      <entry value="0" name="SWARM_SIGMA_NOMINAL"/>
      <entry value="1" name="SWARM_SIGMA_DEGRADED"/>
      <entry value="2" name="SWARM_SIGMA_FAILED"/>
    </enum>
    <enum name="SWARM_TASK_TYPE">
      <entry value="0" name="SWARM_TASK_SEARCH"><description>Agility task: sweep one sector.</description></entry>
      <entry value="1" name="SWARM_TASK_RELAY"><description>Static relay position keeping the mesh connected to the base.</description></entry>
    </enum>
  </enums>
  <messages>
    <message id="60110" name="SWARM_AGENT_STATE">
      <description>Mesh heartbeat of one agent: pose, health vector, FSM state and its view of the assignment.</description>
      <field type="uint32_t" name="time_ms" units="ms">Sender's time since its start.</field>
      <field type="uint32_t" name="epoch">Assignment epoch the sender is in.</field>
      <field type="uint32_t" name="digest">Digest of the assignment the sender holds for its last cleared epoch (0 = none).</field>
      <field type="uint32_t" name="cleared_epoch">Epoch of that assignment.</field>
      <field type="int32_t" name="lat" units="degE7">Latitude.</field>
      <field type="int32_t" name="lon" units="degE7">Longitude.</field>
      <field type="float" name="x" units="m">Swarm-frame north.</field>
      <field type="float" name="y" units="m">Swarm-frame east.</field>
      <field type="float" name="z" units="m">Swarm-frame down.</field>
      <field type="float" name="vx" units="m/s">Velocity north.</field>
      <field type="float" name="vy" units="m/s">Velocity east.</field>
      <field type="float" name="vz" units="m/s">Velocity down.</field>
      <field type="uint16_t" name="task_id">Task being worked on (65535 = none).</field>
      <field type="uint16_t" name="health_seq">Incremented on every change of the health vector.</field>
      <field type="uint16_t" name="cells_searched">Cells this agent knows as searched (its union view).</field>
      <field type="uint8_t" name="agent_id">Agent index (0-based).</field>
      <field type="uint8_t" name="sigma_nav" enum="SWARM_SIGMA">Navigation health.</field>
      <field type="uint8_t" name="sigma_prop" enum="SWARM_SIGMA">Propulsion health.</field>
      <field type="uint8_t" name="sigma_comm" enum="SWARM_SIGMA">Communication health.</field>
      <field type="uint8_t" name="fsm_state">companion.fsm.State value.</field>
      <field type="uint8_t" name="role">companion.fsm.Role value.</field>
      <field type="int8_t" name="battery" units="%">Remaining battery, -1 unknown.</field>
      <extensions/>
      <field type="uint8_t[64]" name="id_sig">Ed25519 signature of the sender's own identity key (agent&lt;i&gt;.id-sign.key) over this message with id_sig zero (companion/claims.py): only agent i can make a claim in agent i's name.</field>
    </message>
    <message id="60111" name="SWARM_TASK_ANNOUNCE">
      <description>A task of the mission (sectors and relay points are derived identically by every agent from the mission; the announcement lets a GCS or late joiner see them).</description>
      <field type="uint32_t" name="epoch">Epoch of the announcing agent.</field>
      <field type="float" name="x" units="m">Task entry point, swarm-frame north.</field>
      <field type="float" name="y" units="m">Task entry point, swarm-frame east.</field>
      <field type="float" name="z" units="m">Task altitude, swarm-frame down.</field>
      <field type="float" name="work_m" units="m">Path length of the task's work.</field>
      <field type="uint16_t" name="task_id">Task id.</field>
      <field type="uint16_t" name="cells">Cells in the task (search).</field>
      <field type="uint8_t" name="agent_id">Announcing agent.</field>
      <field type="uint8_t" name="task_type" enum="SWARM_TASK_TYPE">Task type.</field>
    </message>
    <message id="60112" name="SWARM_BID">
      <description>One chunk of an agent's sealed bids J_ij for an epoch, with the snapshot they were computed from.</description>
      <field type="uint64_t" name="completed">Bitmask of sectors the bidder knows to be completely searched.</field>
      <field type="uint32_t" name="epoch">Epoch the bids are for.</field>
      <field type="float" name="x" units="m">Bidder position at bid time, swarm-frame north.</field>
      <field type="float" name="y" units="m">Bidder position at bid time, swarm-frame east.</field>
      <field type="float[16]" name="cost">J_ij per task; +inf = cannot do.</field>
      <field type="uint16_t[16]" name="task_ids">Task ids of the costs.</field>
      <field type="uint8_t" name="agent_id">Bidder.</field>
      <field type="uint8_t" name="sigma_nav" enum="SWARM_SIGMA">Bidder navigation health.</field>
      <field type="uint8_t" name="sigma_prop" enum="SWARM_SIGMA">Bidder propulsion health.</field>
      <field type="uint8_t" name="sigma_comm" enum="SWARM_SIGMA">Bidder communication health.</field>
      <field type="uint8_t" name="chunk">Chunk index.</field>
      <field type="uint8_t" name="n_chunks">Chunks in this agent's bid set (at least 1; a bidder who abstains sends one empty chunk).</field>
      <field type="uint8_t" name="count">Valid entries in this chunk.</field>
      <extensions/>
      <field type="uint32_t" name="att_seq">health_seq of the bidder's FMU attestation (SWARM_HEALTH_ATTESTATION) whose charge the bids were computed on: every receiver judges the bids against that charge (companion/auction.py over_charge).</field>
      <field type="uint8_t" name="att_soc" units="%">The state of charge that attestation carries (255: bids made without one, only on tasks the bidder holds).</field>
      <field type="uint8_t[64]" name="id_sig">Ed25519 signature of the sender's own identity key (agent&lt;i&gt;.id-sign.key) over this message with id_sig zero (companion/claims.py): only agent i can make a claim in agent i's name.</field>
    </message>
    <message id="60113" name="SWARM_AWARD">
      <description>One chunk of the assignment an agent cleared for an epoch (every agent clears the same market the same way).</description>
      <field type="uint64_t" name="participants">Bitmask of agents whose bids were cleared.</field>
      <field type="uint32_t" name="epoch">Epoch.</field>
      <field type="uint32_t" name="digest">Digest of the whole assignment.</field>
      <field type="uint16_t[20]" name="task_ids">Task ids.</field>
      <field type="uint8_t[20]" name="winners">Winner agent per task (255 = unassigned).</field>
      <field type="uint8_t" name="agent_id">Sender.</field>
      <field type="uint8_t" name="chunk">Chunk index.</field>
      <field type="uint8_t" name="n_chunks">Chunks of the assignment.</field>
      <field type="uint8_t" name="count">Valid entries in this chunk.</field>
      <extensions/>
      <field type="uint8_t[64]" name="id_sig">Ed25519 signature of the sender's own identity key (agent&lt;i&gt;.id-sign.key) over this message with id_sig zero (companion/claims.py): only agent i can make a claim in agent i's name.</field>
    </message>
    <message id="60114" name="SWARM_COVERAGE">
      <description>A chunk of the sender's view of searched cells (bit i of the chunk = cell offset+i).</description>
      <field type="uint16_t" name="offset">First cell index of the chunk.</field>
      <field type="uint16_t" name="cells_total">Cells in the mission grid.</field>
      <field type="uint8_t" name="agent_id">Sender.</field>
      <field type="uint8_t[32]" name="bitmap">256 cells, little-endian bit order.</field>
      <extensions/>
      <field type="uint8_t[64]" name="id_sig">Ed25519 signature of the sender's own identity key (agent&lt;i&gt;.id-sign.key) over this message with id_sig zero (companion/claims.py): only agent i can make a claim in agent i's name.</field>
    </message>
    <message id="60115" name="SWARM_TARGET_REPORT">
      <description>A target detected by an agent.</description>
      <field type="uint32_t" name="time_ms" units="ms">Sender's time of detection.</field>
      <field type="float" name="x" units="m">Swarm-frame north of the target.</field>
      <field type="float" name="y" units="m">Swarm-frame east of the target.</field>
      <field type="float" name="confidence">Detection probability of the frame that found it.</field>
      <field type="uint16_t" name="target_id">Target id.</field>
      <field type="uint8_t" name="agent_id">Finder.</field>
      <extensions/>
      <field type="uint8_t[64]" name="id_sig">Ed25519 signature of the sender's own identity key (agent&lt;i&gt;.id-sign.key) over this message with id_sig zero (companion/claims.py): only agent i can make a claim in agent i's name.</field>
    </message>
    <message id="60116" name="SWARM_HEALTH_ATTESTATION">
      <description>An FMU's signed health vector (swarm_proto/attestation.py), relayed unchanged by its companion: receivers verify it with that agent's FMU public key and use only attested health in J_ij and clearing, only an attested charge and position in judging its bids.</description>
      <field type="uint32_t" name="health_seq">FMU attestation sequence number.</field>
      <field type="uint32_t" name="time_s" units="s">FMU time, seconds since 2015-01-01.</field>
      <field type="uint16_t" name="agent">Agent the FMU belongs to.</field>
      <field type="uint16_t" name="time_ms" units="ms">Milliseconds of the FMU time.</field>
      <field type="uint8_t" name="sigma_nav" enum="SWARM_SIGMA">Navigation health.</field>
      <field type="uint8_t" name="sigma_prop" enum="SWARM_SIGMA">Propulsion health.</field>
      <field type="uint8_t" name="sigma_comm" enum="SWARM_SIGMA">Communication health.</field>
      <field type="uint8_t" name="mode">Supervisory action the FMU imposes (fmu_gateway.contracts.Action).</field>
      <field type="uint8_t" name="failed_motor">Failed motor 1..6, 0 = none.</field>
      <field type="uint8_t" name="soc" units="%">Battery state of charge the FMU read.</field>
      <field type="int32_t" name="pos_n" units="cm">The FMU's navigation solution (the one it fences on), north of the vehicle's home; INT32_MIN = not available. Receivers place it in the mission frame by the agent's home and police the position of its bids against it (companion/auction.py position_off).</field>
      <field type="int32_t" name="pos_e" units="cm">The FMU's navigation solution, east of the vehicle's home; INT32_MIN = not available.</field>
      <field type="uint8_t[64]" name="signature">Ed25519 signature by the FMU's own key.</field>
    </message>
  </messages>
</mavlink>
