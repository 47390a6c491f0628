"""The action-conditioned value study: conditioning on branches, ridge readout, endpoints, report."""
