"""Deployment of flexhil services to an onboard computer (``flexhil deploy onboard``)."""
