MODULE SLVS_PathOpt
    ! SLVS path optimisation on the controller side (RobotWare 6 with 689-1 Externally
    ! Guided Motion). The PC (slvs_bringup path_optimizer --cell rws) drives this program
    ! through the PERS variables below over RWS (Robot Web Services):
    !
    !   PC                                   RAPID
    !   nSlvsPoint := k; bSlvsGo := TRUE  -> MoveL pSlvsPath{k}; EGM session starts
    !                                     <- bSlvsAtPoint := TRUE
    !   servo/servo_to until convergence     (EGM: the PC streams pose references)
    !   bSlvsConverged := TRUE            -> EGMStop; pSlvsCorr{k} := CRobT();
    !                                     <- pSlvsReached, bSlvsStored := TRUE
    !   read pSlvsReached, store point k on disk, next k ...
    !   nSlvsPoint := 0; bSlvsGo := TRUE  -> program ends (pSlvsCorr holds the new path)
    !
    ! The PC stores every reached pose itself (atomically, one file per point) and resumes
    ! at the first unfinished point after a crash; pSlvsCorr is the controller's own copy.
    ! Positions in mm, orientations [q1, q2, q3, q4] = [w, x, y, z], all in wobj0.
    ! UdpUc device "SLVS_PC": the PC's address and the egm_bridge port (6511) in the
    ! controller configuration (Communication > Transmission Protocol).

    ! --- handshake with the PC (RWS: /rw/rapid/symbol/data/RAPID/T_ROB1/SLVS_PathOpt/...)
    PERS num nSlvsPoint := 0;          ! PC -> RAPID: 1-based point to go to; 0: finish
    PERS bool bSlvsGo := FALSE;        ! PC -> RAPID: act on nSlvsPoint
    PERS bool bSlvsAtPoint := FALSE;   ! RAPID -> PC: at the point, EGM session running
    PERS bool bSlvsConverged := FALSE; ! PC -> RAPID: servo finished (converged or not)
    PERS bool bSlvsStored := FALSE;    ! RAPID -> PC: reached pose in pSlvsReached
    PERS robtarget pSlvsReached := [[0,0,0],[1,0,0,0],[0,0,0,0],
                                    [9E+09,9E+09,9E+09,9E+09,9E+09,9E+09]];

    ! --- the offline-programmed path (written by slvs_bringup.rapid, e.g. 8 points) and
    !     the torch tool; replace with your offline program's module.
    PERS tooldata tSlvsTorch := [TRUE,[[0,0,450],[1,0,0,0]],[1,[0,0,100],[1,0,0,0],0,0,0]];
    CONST num nSlvsMax := 72;
    PERS robtarget pSlvsPath{nSlvsMax};
    PERS robtarget pSlvsCorr{nSlvsMax};

    ! --- EGM set-up
    VAR egmident egmSlvs;
    ! convergence bounds are not used to end the session (the PC decides, \NoWaitCond),
    ! but EGMRunPose needs them: +-0.01 mm / +-0.01 deg
    CONST egm_minmax egmConvLin := [-0.01, 0.01];
    CONST egm_minmax egmConvRot := [-0.01, 0.01];
    CONST pose poseCorr := [[0,0,0],[1,0,0,0]];
    CONST pose poseSens := [[0,0,0],[1,0,0,0]];
    CONST speeddata vSlvsApproach := [50, 20, 5000, 1000];

    PROC SlvsPathOpt()
        VAR num k;
        bSlvsAtPoint := FALSE;
        bSlvsStored := FALSE;
        bSlvsConverged := FALSE;
        EGMReset egmSlvs;
        EGMGetId egmSlvs;
        ! \CommTimeout: the session stops when the PC goes silent (the PC also stops the
        ! robot itself: the bridge sends zero speed on a stale command every cycle)
        EGMSetupUC ROB_1, egmSlvs, "default", "SLVS_PC" \Pose \CommTimeout:=1;
        WHILE TRUE DO
            WaitUntil bSlvsGo;
            bSlvsGo := FALSE;
            k := nSlvsPoint;
            IF k = 0 THEN
                EGMReset egmSlvs;
                RETURN;
            ENDIF
            bSlvsStored := FALSE;
            ! 1. the preplanned point
            MoveL pSlvsPath{k}, vSlvsApproach, fine, tSlvsTorch \WObj:=wobj0;
            ! 2. the EGM session: pose references from the PC in the base frame
            EGMActPose egmSlvs \Tool:=tSlvsTorch \WObj:=wobj0, poseCorr, EGM_FRAME_BASE,
                poseSens, EGM_FRAME_BASE \x:=egmConvLin \y:=egmConvLin \z:=egmConvLin
                \rx:=egmConvRot \ry:=egmConvRot \rz:=egmConvRot \LpFilter:=20
                \SampleRate:=4 \MaxPosDeviation:=20 \MaxSpeedDeviation:=20;
            EGMRunPose egmSlvs, EGM_STOP_HOLD \NoWaitCond \x \y \z \rx \ry \rz
                \CondTime:=1000 \RampInTime:=0.05 \PosCorrGain:=1;
            bSlvsAtPoint := TRUE;
            ! 3. the PC servos until its features converge, then says so
            WaitUntil bSlvsConverged \MaxTime:=120;
            EGMStop egmSlvs, EGM_STOP_HOLD;
            ! 4. the reached pose: the corrected path point
            pSlvsReached := CRobT(\Tool:=tSlvsTorch \WObj:=wobj0);
            pSlvsCorr{k} := pSlvsReached;
            bSlvsAtPoint := FALSE;
            bSlvsConverged := FALSE;
            bSlvsStored := TRUE;
        ENDWHILE
    ERROR
        IF ERRNO = ERR_UDPUC_COMM THEN
            ! 41822 "No data from the UdpUc device": the PC stopped streaming
            TPWrite "SLVS: EGM communication timeout at point " \Num:=k;
            bSlvsAtPoint := FALSE;
            EGMReset egmSlvs;
            EGMGetId egmSlvs;
            EGMSetupUC ROB_1, egmSlvs, "default", "SLVS_PC" \Pose \CommTimeout:=1;
            RETRY;
        ELSEIF ERRNO = ERR_WAIT_MAXTIME THEN
            TPWrite "SLVS: no convergence report from the PC at point " \Num:=k;
            EGMStop egmSlvs, EGM_STOP_HOLD;
            bSlvsAtPoint := FALSE;
            TRYNEXT;
        ENDIF
    ENDPROC

    PROC SlvsWeldCorrected()
        ! Replay the corrected path (after SlvsPathOpt) with the torch.
        VAR num k;
        FOR k FROM 1 TO nSlvsMax DO
            IF pSlvsCorr{k}.trans.x <> 0 OR pSlvsCorr{k}.trans.y <> 0 THEN
                MoveL pSlvsCorr{k}, v10, z1, tSlvsTorch \WObj:=wobj0;
            ENDIF
        ENDFOR
    ENDPROC
ENDMODULE
