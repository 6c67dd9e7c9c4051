"""DriveWorld models: one module per paper concept; ``driveworld.models.build`` assembles them from config."""
