# Diagnostic upper bound (not a Table-1 row): the simulator's true event count so far (clicks, wipe
# rounds, cup lifts) as one memory token, plus FM-VLA's state-window token. Same slot and zero-init
# projector as a learned memory, so its success rate is what a perfect force memory could reach with
# this policy and budget. Needs the simulator (obs['events_so_far']); no robot has it.
defaults:
  - none
name: event_oracle
row: event_oracle
long_history: events
encoder: count
max_events: 4  # counts >= 4 share one code (every paper task stops by 3)
state_window: true
