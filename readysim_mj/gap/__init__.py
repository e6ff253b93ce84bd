"""Sim-to-real gap: paired channels, gap map, effect library, attribution, report, twins,
saved twins, table-level runs and the real cases (:mod:`readysim_mj.gap.real`)."""

from readysim_mj.gap.attribution import Diagnosis, Fit, Screen, diagnose, fit_effects, screen
from readysim_mj.gap.channels import ChannelSet, Measurement, pair
from readysim_mj.gap.deform import KneeSettle, settle_frames
from readysim_mj.gap.effects import (
    EFFECTS,
    Effect,
    Param,
    effect_names,
    get_effect,
    register_effect,
)
from readysim_mj.gap.gapmap import CellStats, excess_by_channel, gap_map, overall_gap, rank_cells
from readysim_mj.gap.pipeline import RunInputs, RunOutput, make_inputs, run_pipeline
from readysim_mj.gap.report import diagnosis_json, summary_sentences, write_report
from readysim_mj.gap.store import load_measurement, load_twin, save_measurement, save_twin
from readysim_mj.gap.tables import TableInputs, table_runner
from readysim_mj.gap.twins import NoiseSpec, Twin, make_twin, parse_effect_spec

__all__ = [
    "CellStats", "ChannelSet", "Diagnosis", "EFFECTS", "Effect", "Fit", "Measurement", "NoiseSpec",
    "Param", "RunInputs", "RunOutput", "Screen", "Twin", "diagnose", "diagnosis_json",
    "effect_names", "excess_by_channel", "fit_effects", "gap_map", "get_effect", "make_inputs",
    "make_twin", "overall_gap", "pair", "parse_effect_spec", "rank_cells", "register_effect",
    "run_pipeline", "screen", "summary_sentences", "write_report", "load_measurement", "load_twin",
    "save_measurement", "save_twin", "TableInputs", "table_runner", "KneeSettle", "settle_frames",
]
