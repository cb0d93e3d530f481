"""The parts of the faithfulness evaluation (`attnscope_recorder.faithfulness` puts them
together): `curves` (tie-averaged deletion/insertion curves, Shapley values, agreement),
`measures` (how a curve's deviation is scaled), `stats` (bootstrap intervals, Kendall's tau),
`study` (a directory of evaluated episodes, per method, task and strategy). NumPy only."""
