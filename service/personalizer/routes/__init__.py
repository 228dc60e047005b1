"""The Personalizer's routes, one module a resource, each registered under both API shapes' paths.

`events` (rank, reward, activate), `policy` (configurations/policy), `admin` (the model, its
properties, the logs), `evaluations` (offline evaluations: /v1.0's, and the 2022-09-01-preview's
create, list and get). service/personalizer/router.py (/v1.0) and preview.py (2022-09-01-preview)
register them.
"""
