"""The studies: commands that plan, run and judge many experiments through the runner
(``nhstab reproduce``, ``nhstab robustness``, ``nhstab tune``)."""
