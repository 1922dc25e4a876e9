# One camera exposure of one projected fringe pattern, with the pattern's metadata.
# A sequence is complete when frames index = 0 .. count-1 of one sequence_id arrived in order.
# An HDR capture is exposure_count such sequences in consecutive sequence_ids, one per exposure.
# `kind` says what the sequence is: a fringe set (the phase_decoder's input) or a
# calibration view (slvs_phase.patterns.CalibrationSequence: white, black, a column set, a
# row set; group_periods_px / group_steps then describe the set of this frame's direction,
# empty for a flat frame). The phase_decoder ignores anything but KIND_FRINGE.

uint8 KIND_FRINGE=0
uint8 KIND_CALIBRATION=1

std_msgs/Header header      # stamp = exposure time (camera clock); frame_id = camera optical frame
uint32 sequence_id          # increments for every capture sequence; frames of one sequence share it
uint16 index                # 0-based frame index within the sequence
uint16 count                # number of frames in the whole sequence
FringePattern pattern       # the pattern that lit this exposure
float64[] group_periods_px  # fringe period of every group of the set, projector pixels (group order)
uint16[] group_steps        # phase steps N of every group of the set (group order)
sensor_msgs/Image image     # the exposure: mono8 or mono16, same header as above
float64 exposure_time       # s, the camera exposure the driver set for this frame; 0 = not set (unknown)
uint8 exposure_index        # 0-based exposure of an HDR capture this frame's sequence is (0: single)
uint8 exposure_count        # exposures (sequences, consecutive sequence_id) of the capture; 1 (or 0) = no HDR
uint8 kind                  # KIND_FRINGE (0) or KIND_CALIBRATION (1)
