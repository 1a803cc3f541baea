# A user-defined mission (the mission group sets mission.file and its options).
defaults:
  - base
  - _self_

name: mission
num_flights: ${mission.num_flights}
first_flight_id: 0
duration_s: null          # null: the mission's own length; a number cuts every flight there
loops: null
