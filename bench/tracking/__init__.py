"""MLflow tracking, the matrix, tables and the leaderboard."""
