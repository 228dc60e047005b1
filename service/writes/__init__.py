"""The write path every feature's durable writes go through: group commit, one writer per process.

Shared machinery, not a feature: it knows none. A feature declares its writes as operations
(`operation.Write`) that apply themselves on an open transaction (`sql.WriteSql`); the writer
(`writer.Writer`) gathers the operations in flight, runs each kind's together in ONE transaction
(`transactions.Transactions`, what differs between SQLite and PostgreSQL), commits once and answers
each request. The policies' decisions, rewards and episode ends (service/policies/writes.py) and the
Personalizer's rank events (service/personalizer/ranks.py) are its kinds today.

Modules: operation (Write, Answer, Outcome), sql (the statements every write shares: the
Idempotency-Key's fence), transactions (the writer's connection and its transactions), writer
(Writer, Batcher).
"""
