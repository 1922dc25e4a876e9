"""Camera and projector backends of the trigger driver, and the capture sequencer.

Modules: `base` (the interface and errors), `sequencer` (one sequence, timeouts, retries),
`worker` (the thread that owns the devices), `sim_backend` (sim_camera over topics),
`files_backend` (recorded frames + YAML manifest), `genicam_backend` (harvesters),
`projector_window` (a full-screen pygame window), `lightcrafter` (TI DLP LightCrafter 4500
over USB). Optional third-party libraries are imported only by the backend that needs them.
"""
