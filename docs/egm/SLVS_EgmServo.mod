MODULE SLVS_EgmServo
    ! One EGM pose-servo session at the robot's current pose, with the settings egm_bridge
    ! (slvs_servo) assumes. RobotWare 6 (>= 6.07 for EGMStreamStart) with option 689-1
    ! Externally Guided Motion. For the path optimiser's point-by-point program, see
    ! docs/rapid/SLVS_PathOpt.mod: it uses the same EGM settings.
    !
    ! What the bridge assumes (docs/egm/README.md):
    ! - poses in EGM_FRAME_BASE for both the correction and the sensor frame, i.e.
    !   planned.cartesian is the pose of the \Tool in the base frame (mm, quaternion);
    ! - \Tool here = the bridge's e_T_tool parameter (tool0: identity; a torch TCP: e_T_t);
    ! - \SampleRate:=4 (250 Hz) and \PosCorrGain:=1: the bridge sends an integrated pose
    !   reference and its speed (speedRef, mm/s and deg/s), and answers every packet;
    ! - \MaxSpeedDeviation above the bridge's max_linear_speed (mm/s) and
    !   max_angular_speed (deg/s) so supervision does not trip on normal commands;
    ! - \CommTimeout: the controller ends the session when the PC goes silent (41822).
    !
    ! UdpUc device "SLVS_PC": the PC's address and egm_bridge's port, see SLVS_EgmUdpUc.cfg.

    VAR egmident egmSlvs;
    ! Convergence bounds (egm_minmax, mm and deg). With \CondTime the session ends once the
    ! robot stayed this close to the reference for that long; while servoing slowly the
    ! error can already be this small, so pick \CondTime longer than any pause of the servo
    ! (or use \NoWaitCond + EGMStop as SLVS_PathOpt.mod does).
    CONST egm_minmax egmConvLin := [-0.05, 0.05];
    CONST egm_minmax egmConvRot := [-0.05, 0.05];
    CONST pose poseCorr := [[0,0,0],[1,0,0,0]];
    CONST pose poseSens := [[0,0,0],[1,0,0,0]];
    CONST num nCondTime := 5;          ! s: at rest within the bounds this long ends it
    CONST num nCommTimeout := 1;       ! s: no EgmSensor this long ends it (41822)

    PROC SlvsEgmServo()
        EGMReset egmSlvs;
        EGMGetId egmSlvs;
        EGMSetupUC ROB_1, egmSlvs, "default", "SLVS_PC" \Pose \CommTimeout:=nCommTimeout;
        ! optional: stream feedback before and between sessions, so egm_bridge publishes
        ! robot/pose then too; it starts each servo session (new anchor and workspace box)
        ! on the transition to MCI_RUNNING, or on the first packet after a silence when
        ! the controller only sends during EGMRunPose
        EGMStreamStart egmSlvs \SampleRate:=4;
        EGMActPose egmSlvs \Tool:=tool0 \WObj:=wobj0, poseCorr, EGM_FRAME_BASE,
            poseSens, EGM_FRAME_BASE \x:=egmConvLin \y:=egmConvLin \z:=egmConvLin
            \rx:=egmConvRot \ry:=egmConvRot \rz:=egmConvRot \LpFilter:=20
            \SampleRate:=4 \MaxPosDeviation:=20 \MaxSpeedDeviation:=20;
        ! blocks until convergence held for \CondTime, or the comm timeout (ERROR below)
        EGMRunPose egmSlvs, EGM_STOP_HOLD \x \y \z \rx \ry \rz
            \CondTime:=nCondTime \RampInTime:=0.05 \PosCorrGain:=1;
        EGMStreamStop egmSlvs;
        EGMReset egmSlvs;
    ERROR
        IF ERRNO = ERR_UDPUC_COMM THEN
            ! 41822 "No data from the UdpUc device": wrong address or port, a firewall,
            ! or egm_bridge not running. The robot holds (EGM_STOP_HOLD).
            TPWrite "SLVS: EGM communication timeout";
            EGMReset egmSlvs;
            TRYNEXT;
        ENDIF
    ENDPROC

    PROC main()
        ! e.g. MoveL to the path point first (the simulator's sim/move_flange), then:
        SlvsEgmServo;
    ENDPROC
ENDMODULE
