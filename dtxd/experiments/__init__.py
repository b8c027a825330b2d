"""The paper's experiments on the twin: `dtxd eval`, its report and metrics, the oracle, the scripted demo."""
