"""The vehicle in the loop: its parameters and MJCF (:mod:`.vehicle`), the tracking controller
(:mod:`.controller`), wind (:mod:`.wind`), the batched rollout (:mod:`.rollout`) and the physics
engines behind one interface (:mod:`.engines`)."""
