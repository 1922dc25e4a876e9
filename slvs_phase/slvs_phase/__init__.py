"""SLVS phase: fringe patterns, phase decoding, cylinder axis and seam extraction.

Nodes: trigger_driver, phase_decoder, feature_extractor (slvs_phase.nodes).
"""
