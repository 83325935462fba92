"""Thin rclpy adapters over the pure model: topics, parameters, time and logging."""
