"""Episodes and their review: one episode's record, the paper's plots of it, its Rerun recording and the
scene it shows, what a stage logs about the episodes it reviewed, and the oracle's demonstrations."""
