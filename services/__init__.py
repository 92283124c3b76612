"""flexhil services: one package each, a pure ``core/`` plus a thin Zenoh ``service.py`` shell."""
