# A user-defined mission (see conf/mission/default.yaml for mission.file and its options).
name: mission
num_flights: ${mission.num_flights}
first_flight_id: 0
duration_s: null          # null: the mission's own length; a number cuts every flight there
loops: null
