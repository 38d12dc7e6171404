"""The solver: Taichi kernels and their launchers, and nothing of the test they run.

Holds the one ``ti.init`` (runtime), the storage layouts, the static Model, the dynamic
State and the Control, the contact laws (pure ``ti.func``), contacts, neighbour lists
and reordering, integration, the boundaries' kernels, the periodic cell (Lees-Edwards images,
its search and stress), the step kernels (step: one parallel loop a phase, or a team of CPU
workers a run of steps, whose yield is native/yield.bc), the stepper (simulation), and
the helpers that keep idle cores awake (awake). May import ``tdem.config`` and
nothing else of tdem.
"""
