"""Episodes and their review: one episode's record, the paper's plots of it, its Rerun recording (the arm
and the lever from their URDFs), what a stage logs about the episodes it reviewed, and the oracle's
demonstrations."""
